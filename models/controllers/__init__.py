"""Controller laws: each a pure function of gains, design model, measurement, reference and its
own state, written once with CasADi operations (`tuner.steps` turns each into one compiled
symbolic step). Registry: `CONTROLLERS[name]`."""

from __future__ import annotations

from models.controllers.absmc import ABSMC
from models.controllers.base import ControllerLaw, Measurement, Reference, Theta
from models.controllers.pi import PI
from models.controllers.smc import SMC, SMC_DOB

CONTROLLERS: dict[str, ControllerLaw] = {c.name: c for c in (ABSMC, SMC_DOB, SMC, PI)}

__all__ = ["CONTROLLERS", "ControllerLaw", "Measurement", "Reference", "Theta"]
