"""The server's per-job budget caps, applied to a submitted job spec after
`tuner.service.validate_job` normalised it.

Caps: `budget.max_simulations <= TUNER_MAX_SIMULATIONS`, `budget.max_wall_s <= TUNER_MAX_WALL_S`.

- A value the client set explicitly above a cap: with `TUNER_BUDGET_POLICY=reject` (the default)
  a 422 naming the field (`body.budget.max_simulations`); with `clamp` it is lowered to the cap.
- A value the client did not set (a default filled in by the tuner) is lowered to the cap silently.
- A budget entry missing from the normalised spec is set to the cap, so every job has a bound.
"""

from __future__ import annotations

import copy
from typing import Any

from api.settings import Settings
from models.errors import InvalidInput

BUDGET_KEY = "budget"


def _caps(settings: Settings) -> dict[str, float | int]:
    return {"max_simulations": settings.max_simulations, "max_wall_s": settings.max_wall_s}


def apply_caps(raw: dict[str, Any], spec: dict[str, Any], settings: Settings) -> dict[str, Any]:
    """Return `spec` (normalised) with the caps applied; `raw` is what the client sent."""
    out = copy.deepcopy(spec)
    raw_budget = raw.get(BUDGET_KEY)
    raw_budget = raw_budget if isinstance(raw_budget, dict) else {}
    budget = out.get(BUDGET_KEY)
    if budget is None:
        budget = {}
    if not isinstance(budget, dict):  # the tuner's own shape; nothing we can cap
        return out
    for name, cap in _caps(settings).items():
        value = budget.get(name)
        explicit = raw_budget.get(name) is not None
        if value is None:
            budget[name] = cap
            continue
        if isinstance(value, bool) or not isinstance(value, int | float):
            continue  # validate_job accepted it; not ours to judge
        if value > cap:
            if explicit and settings.budget_policy == "reject":
                raise InvalidInput(
                    f"{BUDGET_KEY}.{name}", f"must be <= {cap} on this server (got {value})"
                )
            budget[name] = type(value)(cap) if isinstance(value, int) else float(cap)
    out[BUDGET_KEY] = budget
    return out
