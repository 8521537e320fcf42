"""Issue 19: batch rollouts in SIMD lanes (`tuner.lanes`) agree with the scalar rollouts lane by
lane, lanes are independent of each other, diverging lanes are masked, and `TUNER_SIMD=0` or a
CPU without AVX2 keeps the scalar path."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

import tuner
from models.metrics import SUMMARY
from models.scenario import Scenario, preset, scenario_from_document
from tests.reference_model import simulate_reference
from tuner import lanes
from tuner.executor import (
    SUMMARY_KERNEL,
    LocalExecutor,
    ScenarioBlock,
    _Payload,
    code_id,
    run_tile,
    summary_lanes,
)
from tuner.gains import DEFAULT_GAINS, gain_vector, parse_gains
from tuner.rollout import DEFAULT_SUBSTEPS
from tuner.simulate import prepare

INTEGRATION_TOLERANCE = 5e-3  # tuner.tune.integration_check: reported rmse within 0.5 %
needs_simd = pytest.mark.skipif(not lanes.simd_enabled(), reason="no SIMD lanes here (TUNER_SIMD=0 or no AVX2)")


def gain_matrix(controller: str, n: int = 7) -> np.ndarray:
    """`n` gain sets around the controller's defaults (7: one full group of 4 and a padded one)."""
    base = {"absmc": tuner.PAPER_EXPERIMENT_GAINS}.get(controller, DEFAULT_GAINS[controller])
    g = gain_vector(controller, parse_gains(controller, base))
    cols = [g * (1 + 0.03 * (k - n // 2)) for k in range(n)]
    if controller == "absmc":
        cols[-1] = gain_vector(controller, parse_gains(controller, tuner.PAPER_SIMULATION_GAINS))
    return np.column_stack(cols)


def assert_metrics_close(simd: dict[str, Any], scalar: dict[str, Any], rel: float) -> None:
    assert simd["diverged"] == scalar["diverged"]
    for name, want in scalar.items():
        got = simd[name]
        if name == "diverged" or (got is None and want is None):
            continue
        assert got is not None and want is not None, name
        assert got == pytest.approx(want, rel=rel, abs=1e-300), name


def both_ways(sc: Scenario | str, controller: str, G: np.ndarray) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    prep = prepare(sc, controller)
    S_simd = prep.model.summaries(G, prep.inputs, simd=True)
    S_scalar = prep.model.summaries(G, prep.inputs, simd=False)
    return [prep.metrics(S_simd[:, j]) for j in range(G.shape[1])], [prep.metrics(S_scalar[:, j]) for j in range(G.shape[1])]


def section_14(base: str) -> Scenario:
    """`base` with the servo and sensor dynamics of spec section 14 (more state: the lanes take
    their sizes from the step's functions)."""
    doc = preset(base).document()
    doc["valve"] = {**doc["valve"], "natural_frequency_hz": 120.0}
    doc["sensors"] = {**doc["sensors"], "pressure_lag_s": 0.0005, "encoder_latency_samples": 1}
    doc["name"] = f"{base}-section-14"
    return scenario_from_document(doc)


@needs_simd
@pytest.mark.parametrize("controller", sorted(DEFAULT_GAINS))
def test_paper_ideal_lanes_match_scalar_to_1e_9(controller):
    simd, scalar = both_ways("paper-ideal", controller, gain_matrix(controller))
    for a, b in zip(simd, scalar, strict=True):
        assert not b["diverged"]
        assert_metrics_close(a, b, rel=1e-9)


@needs_simd
@pytest.mark.parametrize("name", ["paper-30m", "paper-50m", "rig-30m", "rig-30m-section-14"])
def test_other_presets_within_the_integration_tolerance(name):
    sc = section_14("rig-30m") if name.endswith("section-14") else preset(name)
    simd, scalar = both_ways(sc, "absmc", gain_matrix("absmc"))
    for a, b in zip(simd, scalar, strict=True):
        assert not b["diverged"]
        assert_metrics_close(a, b, rel=INTEGRATION_TOLERANCE)


@needs_simd
@pytest.mark.parametrize("name", ["paper-30m", "paper-50m", "paper-ideal"])
@pytest.mark.parametrize("which", ["simulation", "experiment"])
def test_simd_batch_matches_reference(name, which):
    """tests/tuner/test_against_reference.py's metric checks, on the SIMD batch's metrics."""
    gains = {"simulation": tuner.PAPER_SIMULATION_GAINS, "experiment": tuner.PAPER_EXPERIMENT_GAINS}[which]
    (ours,) = tuner.simulate_many(preset(name), [gains], substeps=DEFAULT_SUBSTEPS)
    assert prepare(preset(name)).model.lanes() is not None  # the batch ran in lanes
    ref = simulate_reference(preset(name).document(), gains, substeps=DEFAULT_SUBSTEPS)["metrics"]
    assert not ours["diverged"] and not ref["diverged"]
    assert ours["rmse_deg"] == pytest.approx(ref["rmse_deg"], rel=5e-3)
    assert abs(ours["max_deg"] - ref["max_deg"]) <= 0.002
    assert ours["sat_frac"] == pytest.approx(ref["sat_frac"], abs=0.01)


def variations(n: int) -> list[Scenario]:
    """`n` scenarios of one structure: paper-30m with other truth factors, loads and noise seeds."""
    out = []
    for k in range(n):
        doc = preset("paper-30m").document()
        doc["name"] = f"paper-30m-v{k}"
        doc["truth_factors"] = {**doc["truth_factors"], "mass": 0.8 + 0.1 * k, "leakage": 1.0 + 0.2 * k}
        doc["sensors"] = {**doc["sensors"], "noise_seed": 100 + k}
        for term in doc["load"]:
            if term["kind"] == "decaying":
                term["force_n"] *= 0.9 + 0.05 * k
        out.append(scenario_from_document(doc))
    return out


@needs_simd
def test_lanes_across_scenarios_are_independent_and_match_scalar():
    preps = [prepare(sc) for sc in variations(6)]
    assert len({id(p.model.lanes()) for p in preps}) == 1  # one structure: they share lanes
    G = gain_matrix("absmc", 3)
    together = summary_lanes([p.model for p in preps], [p.inputs for p in preps], G, 2)  # 18 pairs
    for s, p in enumerate(preps):
        alone = p.model.summaries(G, p.inputs, simd=True)  # this scenario's candidates only
        scalar = p.model.summaries(G, p.inputs, simd=False)
        for b in range(G.shape[1]):
            single = p.model.lanes().summaries(G[:, [b]], [p.inputs], 1)[:, 0]  # one lane, three padding
            assert np.array_equal(together[s][b][0], alone[:, b])  # a lane's result is its own
            assert np.array_equal(single, alone[:, b])
            assert_metrics_close(p.metrics(alone[:, b]), p.metrics(scalar[:, b]), rel=INTEGRATION_TOLERANCE)


@needs_simd
def test_executor_and_dask_tile_use_lanes():
    preps = [prepare(sc) for sc in variations(3)] + [prepare("paper-50m")]
    block = ScenarioBlock(preps)
    assert all("+lanes_" in c for c in block.codes)  # workers must run the same lane code
    G = gain_matrix("absmc", 5)
    S = LocalExecutor().summaries(block, G)
    payloads = [_Payload(m.key, c, i) for m, c, i in zip(block.models, block.codes, block.inputs, strict=True)]
    tile, busy = run_tile(SUMMARY_KERNEL, payloads, G)
    assert busy > 0
    for s, p in enumerate(preps):
        scalar = p.model.summaries(G, p.inputs, simd=False)
        for b in range(G.shape[1]):
            assert np.array_equal(tile[s][b][0], S[s, :, b])  # Dask tiles: the same lanes, bit for bit
            assert_metrics_close(p.metrics(S[s, :, b]), p.metrics(scalar[:, b]), rel=INTEGRATION_TOLERANCE)


def diverging(force_n: float) -> Scenario:
    doc = preset("paper-30m").document()
    doc["load"].append({"kind": "step", "force_n": force_n, "time_s": 1.0})
    doc["name"] = f"paper-30m-step-{force_n:g}"
    return scenario_from_document(doc)


@needs_simd
def test_diverging_lane_is_masked():
    bad, good = prepare(diverging(-5e9)), prepare(diverging(-50.0))  # one structure, one goes non-finite
    assert bad.model is good.model
    lm = good.model.lanes()
    g = gain_matrix("absmc", 1)[:, 0]
    out = np.empty((4, len(SUMMARY)))
    lm.group([g, g, g, g], [good.inputs, bad.inputs, good.inputs, bad.inputs], out)
    alone = good.model.summaries(g[:, None], good.inputs, simd=True)[:, 0]
    scalar_bad = bad.model.summaries(g[:, None], bad.inputs, simd=False)[:, 0]
    assert bad.metrics(scalar_bad)["diverged"] is True
    for lane in (1, 3):
        assert bad.metrics(out[lane]) == bad.metrics(scalar_bad)  # diverged, nulls, as the scalar run
        assert not math.isfinite(out[lane][SUMMARY.index("checksum")])
    for lane in (0, 2):  # the diverging neighbours leave the other lanes as they are alone
        assert np.array_equal(out[lane], alone)
    # A group whose every lane diverged stops early; its lanes still report diverged.
    n = lm.group([g, g], [bad.inputs, bad.inputs], out[:2])
    assert n < bad.scenario.n_samples + 1
    assert bad.metrics(out[0])["diverged"] is True and bad.metrics(out[1])["diverged"] is True


def test_tuner_simd_0_keeps_the_scalar_path(monkeypatch):
    prep = prepare("paper-30m")
    G = gain_matrix("absmc", 3)
    scalar = prep.model.summaries(G, prep.inputs, simd=False)
    monkeypatch.setenv("TUNER_SIMD", "0")
    assert not lanes.simd_enabled() and prep.model.lanes() is None
    assert np.array_equal(prep.model.summaries(G, prep.inputs), scalar)
    block = ScenarioBlock([prep])
    assert "+lanes_" not in block.codes[0]
    assert np.array_equal(LocalExecutor().summaries(block, G)[0], scalar)
    (many,) = tuner.simulate_many("paper-30m", [tuner.PAPER_EXPERIMENT_GAINS], substeps=DEFAULT_SUBSTEPS)
    assert many == prep.metrics(scalar[:, 1])  # G[:, 1]: the gains


def test_no_avx2_detected_means_scalar(monkeypatch):
    import tuner.compile as compile_

    monkeypatch.setattr(compile_, "cpu_flags", lambda: frozenset({"sse2", "avx"}))
    assert compile_.simd_cpu.__wrapped__() is False  # the detection itself, uncached
    monkeypatch.setattr(lanes, "simd_cpu", lambda: False)
    assert not lanes.simd_enabled()
    assert prepare("paper-30m").model.lanes() is None


def test_c_statements_follow_c99_semantics_for_nan():
    """fmin/fmax ignore a NaN operand (C99), comparisons with NaN are 0, if_else_zero's NaN
    condition is true, as in CasADi's generated C: checked by compiling a probe in lanes."""
    if not lanes.simd_enabled():
        pytest.skip("no SIMD lanes here")
    import casadi as ca

    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    f = ca.Function("f", [x, y], [ca.vertcat(ca.fmin(x, y), ca.fmax(x, y), x < y, ca.if_else(x, y, 0), ca.sign(x), ca.floor(x))])
    lines = lanes.c_statements(f, ["x[{}]", "y[{}]"], ["out[{}]"], set(), vector=True)
    src = "#include <math.h>\nvoid probe(const double* restrict x, const double* restrict y, double* restrict out) {\n"
    src += "\n".join("  " + line for line in lines) + "\n}\n"
    lib = lanes.compile_library("lanes_probe", [], lanes.LANE_FLAGS, src)
    assert lib is not None
    import ctypes

    probe = ctypes.CDLL(str(lib)).probe
    for a, b in [(math.nan, 2.0), (2.0, math.nan), (-1.5, 3.0), (0.0, -0.0), (-2.5, -2.5)]:
        xs, ys, out = np.array([a]), np.array([b]), np.empty(6)
        probe(ctypes.c_void_p(xs.ctypes.data), ctypes.c_void_p(ys.ctypes.data), ctypes.c_void_p(out.ctypes.data))
        want = np.array(f(a, b)).ravel()
        assert np.array_equal(out, want, equal_nan=True), (a, b, out, want)


@needs_simd
def test_vector_math_is_within_4_ulp_of_glibc():
    ulps = lanes.vector_math_ulps(1 << 16)
    assert {"cos", "exp", "tanh", "log1p"} <= set(ulps)  # what the presets' steps call
    for name, u in ulps.items():
        assert u["max_ulp"] <= 4, name


def test_ulp_distance():
    a = np.array([1.0, 1.0, -1.0, 0.0, math.inf, math.nan, 1e-310])
    b = np.array([1.0, np.nextafter(1.0, 2.0), np.nextafter(-1.0, -2.0), -0.0, math.inf, math.nan, np.nextafter(1e-310, 0)])
    assert lanes.ulp_distance(a, b).tolist() == [0, 1, 1, 0, 0, 0, 1]
    assert lanes.ulp_distance(np.array([np.nextafter(0.0, 1.0)]), np.array([np.nextafter(0.0, -1.0)]))[0] == 2


def test_code_id_names_the_lane_library():
    prep = prepare("paper-30m")
    cid = code_id(prep.model)
    assert cid.startswith(prep.model.library.stem)
    assert ("+lanes_" in cid) == (prep.model.lanes() is not None)
