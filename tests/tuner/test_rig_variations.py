"""The Monte-Carlo block draws the rig effects (friction scale, dead band, delays) when asked."""

import pytest

from models.errors import InvalidInput
from models.scenario import preset
from tuner.jobspec import MonteCarlo, parse_job
from tuner.variations import draw_scenarios


def test_rig_effects_are_drawn_from_their_ranges():
    mc = MonteCarlo(base="rig-30m", draws=40, seed=3, friction_scale={"low": 0.0, "high": 2.0},
                    deadband_fraction={"low": 0.0, "high": 0.03}, control_delay_samples=[0, 2])
    rig = preset("rig-30m")
    scales, delays, bands = [], set(), []
    for sc in draw_scenarios(mc, "v"):
        scale = sc.friction.coulomb_n / rig.friction.coulomb_n
        assert sc.friction.static_n == pytest.approx(scale * rig.friction.static_n, rel=1e-12)
        assert sc.friction.stribeck_velocity_m_per_s == rig.friction.stribeck_velocity_m_per_s
        scales.append(scale)
        bands.append(sc.valve.deadband_fraction)
        delays.add(sc.control_delay_samples)
    assert 0 <= min(scales) < 0.5 and 1.5 < max(scales) <= 2
    assert 0 <= min(bands) < 0.01 and 0.02 < max(bands) <= 0.03
    assert delays == {0, 2}
    ranged = MonteCarlo(base="rig-30m", draws=30, seed=1, control_delay_samples={"low": 1, "high": 3})
    assert {sc.control_delay_samples for sc in draw_scenarios(ranged, "v")} == {1, 2, 3}


def test_without_rig_fields_the_base_effects_are_kept_and_the_rest_drawn_alike():
    plain = MonteCarlo(base="rig-30m", draws=5, seed=9)
    with_delay = MonteCarlo(base="rig-30m", draws=5, seed=9, control_delay_samples=[3])
    a, b = draw_scenarios(plain, "v"), draw_scenarios(with_delay, "v")
    rig = preset("rig-30m")
    assert all(s.friction == rig.friction and s.control_delay_samples == 1 for s in a)
    assert all(s.valve.deadband_fraction == 0.02 for s in a)
    # the rig draws come after the others of the same scenario: the first one is the same but
    # for its delay
    assert a[0].model_copy(update={"control_delay_samples": 3}) == b[0]
    assert all(s.control_delay_samples == 3 for s in b)
    # paper-30m draws carry no rig effect at all
    assert all("friction" not in s.document() for s in draw_scenarios(MonteCarlo(draws=3), "v"))


@pytest.mark.parametrize(
    ("block", "field"),
    [
        ({"base": "paper-30m", "friction_scale": {"low": 0, "high": 2}}, "variations.friction_scale"),
        ({"base": "rig-30m", "friction_scale": {"low": -1, "high": 2}}, "variations.friction_scale.low"),
        ({"base": "rig-30m", "deadband_fraction": {"low": 0, "high": 0.3}}, "variations.deadband_fraction"),
        ({"base": "rig-30m", "control_delay_samples": [0, 6]}, "variations.control_delay_samples"),
        ({"base": "rig-30m", "control_delay_samples": {"low": 2, "high": 1}}, "variations.control_delay_samples"),
        ({"base": "rig-30m", "control_delay_samples": [1.5]}, "variations.control_delay_samples"),
    ],
)
def test_bad_rig_ranges_are_named(block, field):
    with pytest.raises(InvalidInput) as exc:
        parse_job({"variations": block})
    assert exc.value.field.startswith(field), exc.value
