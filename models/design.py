"""The controller's design model (spec section 2, paper eq. 4), in MPa units.

    x1' = x2
    x2' = th1 x3 - th2 x2 + D
    x3' = -th3 x2 - th4 x3 + th5 u
"""

from __future__ import annotations

from dataclasses import dataclass

from models.scenario import Nominal

PA_PER_MPA = 1e6


@dataclass(frozen=True)
class DesignModel:
    """th1 [m/s^2/MPa], th2 [1/s], th3 [MPa/m], th4 [1/s], th5 [MPa/m^3]."""

    th1: float
    th2: float
    th3: float
    th4: float
    th5: float

    @classmethod
    def from_nominal(cls, n: Nominal) -> DesignModel:
        four_be_vt = 4.0 * n.bulk_modulus_pa / n.total_volume_m3
        return cls(
            th1=n.piston_area_m2 / n.mass_kg * PA_PER_MPA,
            th2=n.viscous_damping_n_s_per_m / n.mass_kg,
            th3=four_be_vt * n.piston_area_m2 / PA_PER_MPA,
            th4=four_be_vt * n.leakage_m3_per_s_pa,
            th5=four_be_vt / PA_PER_MPA,
        )

    def as_tuple(self) -> tuple[float, float, float, float, float]:
        return (self.th1, self.th2, self.th3, self.th4, self.th5)
