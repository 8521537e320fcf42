"""The Lyapunov certificate of the ABSMC (spec section 8, paper eqs. 37-39).

`V3' <= -E^T Q E`, `E = (e1, e2, e3)`; a gain set is admissible when every gain is positive and
Q is positive definite (its three leading principal minors are > 0).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from models.errors import InvalidInput


def q_matrix(k1: float, k2: float, k3: float, c1: float, c2: float, th1: float) -> np.ndarray:
    """The 3x3 symmetric Q of section 8."""
    return np.array(
        [
            [k1 + k3 * c1**2, k3 * c1 * c2, k3 * c1],
            [k3 * c1 * c2, k2 + k3 * c2**2, k3 * c2 - th1 / 2],
            [k3 * c1, k3 * c2 - th1 / 2, k3],
        ]
    )


def q_minors(k1: float, k2: float, k3: float, c1: float, c2: float, th1: float) -> tuple[float, float, float]:
    """The leading principal minors in the closed forms of section 8."""
    m1 = k1 + k3 * c1**2
    m2 = k1 * k2 + k1 * k3 * c2**2 + k2 * k3 * c1**2
    m3 = k1 * k2 * k3 + k1 * k3 * c2 * th1 - (k1 + k3 * c1**2) * th1**2 / 4
    return (m1, m2, m3)


@dataclass(frozen=True)
class Certificate:
    q_minors: tuple[float, float, float] | None
    q_min_eig: float | None
    gains_positive: bool
    admissible: bool
    reason: str | None

    def document(self) -> dict[str, object]:
        return {
            "q_minors": list(self.q_minors) if self.q_minors is not None else None,
            "q_min_eig": self.q_min_eig,
            "gains_positive": self.gains_positive,
            "admissible": self.admissible,
            "reason": self.reason,
        }


# Gains that must be strictly positive / may be zero, per controller.
POSITIVE: dict[str, tuple[str, ...]] = {
    "absmc": ("k1", "k2", "k3", "c1", "c2", "b"),
    "smc_dob": ("c1", "c2", "k", "b"),
    "smc": ("c1", "c2", "k"),
    "pi": ("kp",),
}
NON_NEGATIVE: dict[str, tuple[str, ...]] = {
    "absmc": ("tau2", "tau3", "tau4", "eta"),
    "smc_dob": ("eta",),
    "smc": ("eta",),
    "pi": ("ki",),
}


def certify(controller: str, gains: Mapping[str, float], th1: float) -> Certificate:
    """Admissibility of a gain set; for the ABSMC also the Q minors and smallest eigenvalue.
    Raises `InvalidInput` ("gains") when Q's entries or minors overflow a float."""
    bad = [n for n in POSITIVE.get(controller, ()) if not gains.get(n, 0.0) > 0]
    bad += [n for n in NON_NEGATIVE.get(controller, ()) if gains.get(n, 0.0) < 0]
    positive = not bad
    reason = None if positive else f"gains must be positive: {', '.join(bad)}"
    if controller != "absmc":
        return Certificate(None, None, positive, positive, reason)
    k1, k2, k3, c1, c2 = (float(gains[n]) for n in ("k1", "k2", "k3", "c1", "c2"))
    try:
        minors = q_minors(k1, k2, k3, c1, c2, th1)
        q = q_matrix(k1, k2, k3, c1, c2, th1)
    except OverflowError:  # float ** raises where * gives inf
        minors, q = (math.inf, math.inf, math.inf), np.full((3, 3), math.inf)
    if not (all(math.isfinite(m) for m in minors) and np.isfinite(q).all()):
        raise InvalidInput(
            "gains",
            "out of range: Q of the stability certificate overflows a float "
            f"(k1={k1:g}, k2={k2:g}, k3={k3:g}, c1={c1:g}, c2={c2:g})",
        )
    eig = float(np.linalg.eigvalsh(q).min())
    pd = all(m > 0 for m in minors)
    if positive and not pd:
        reason = "Q is not positive definite (minors " + ", ".join(f"{m:.4g}" for m in minors) + ")"
    return Certificate(minors, eig, positive, positive and pd, reason)
