"""Steps from proven gains toward newly tuned ones (`tuner.trust_step`)."""

from __future__ import annotations

import pytest

from tuner.trust_step import STEP_FRACTIONS, blend, step_toward


def test_blend_is_the_straight_line_between_the_gains():
    old = {"k1": 100.0, "eta": 0.0, "tau3": 9e5}
    new = {"k1": 400.0, "eta": 50.0, "tau3": 7.0}
    assert blend(old, new, 0.0) == pytest.approx(old) and blend(old, new, 1.0) == pytest.approx(new)
    quarter = blend(old, new, 0.25)
    assert quarter == pytest.approx({"k1": 175.0, "eta": 12.5, "tau3": 0.75 * 9e5 + 0.25 * 7.0})
    assert blend({"k1": 1.0, "phi_b": 0.1}, {"k1": 4.0}, 0.5) == pytest.approx({"k1": 2.5, "phi_b": 0.1})


def _judge(safe_below: float, objective: float):
    """A judge of a one-gain law: safe while the gain `k` stays under `safe_below`; objective
    falls as `k` grows (`objective` / k)."""
    calls: list[float] = []

    def judge(g: dict[str, float]):
        calls.append(g["k"])
        ok = g["k"] < safe_below
        return {"gains": g}, ok, "ok" if ok else f"k {g['k']:g} too large", {}, objective / g["k"]
    return judge, calls


def test_the_largest_safe_step_that_beats_the_proven_gains_is_taken():
    judge, calls = _judge(safe_below=300.0, objective=100.0)  # half way (250) is safe
    found, fraction, tried = step_toward({"k": 100.0}, {"k": 400.0}, judge, beat=1.0)
    assert fraction == STEP_FRACTIONS[0] == 0.5 and found is not None and found[0]["gains"]["k"] == pytest.approx(250.0)
    assert len(tried) == 1 and calls == [pytest.approx(250.0)]
    judge, calls = _judge(safe_below=190.0, objective=100.0)  # half way is too far: a quarter
    found, fraction, tried = step_toward({"k": 100.0}, {"k": 400.0}, judge, beat=1.0)
    assert fraction == 0.25 and found is not None and found[0]["gains"]["k"] == pytest.approx(175.0)
    assert [t["safe"] for t in tried] == [False, True] and "too large" in tried[0]["reason"]


def test_no_step_when_none_is_safe_or_none_beats_the_proven_gains():
    judge, _ = _judge(safe_below=110.0, objective=100.0)
    found, fraction, tried = step_toward({"k": 100.0}, {"k": 400.0}, judge, beat=1.0)
    assert found is None and fraction is None and not any(t["safe"] for t in tried) and len(tried) == len(STEP_FRACTIONS)
    judge, _ = _judge(safe_below=1e9, objective=100.0)  # safe, but predicted no better than the proven gains
    found, fraction, tried = step_toward({"k": 100.0}, {"k": 400.0}, judge, beat=0.1)
    assert found is None and all(t["safe"] and t["objective_deg"] > 0.1 for t in tried)
