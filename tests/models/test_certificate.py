import numpy as np
import pytest

from models.certificate import certify, q_matrix, q_minors
from models.design import DesignModel
from models.errors import InvalidInput
from models.scenario import Nominal
from tuner.gains import PAPER_EXPERIMENT_GAINS, PAPER_SIMULATION_GAINS

TH1 = DesignModel.from_nominal(Nominal()).th1


def test_design_model_matches_the_spec():
    th = DesignModel.from_nominal(Nominal())
    assert th.as_tuple() == pytest.approx((5.3714, 20.746, 2.7112e4, 13.267, 1.4421e7), rel=1e-4)


@pytest.mark.parametrize("g", [PAPER_SIMULATION_GAINS, PAPER_EXPERIMENT_GAINS])
def test_minors_by_hand(g):
    k1, k2, k3, c1, c2 = (g[n] for n in ("k1", "k2", "k3", "c1", "c2"))
    # section 8, written out
    m1 = k1 + k3 * c1 * c1
    m2 = k1 * k2 + k1 * k3 * c2 * c2 + k2 * k3 * c1 * c1
    m3 = k1 * k2 * k3 + k1 * k3 * c2 * TH1 - (k1 + k3 * c1 * c1) * TH1 * TH1 / 4
    assert q_minors(k1, k2, k3, c1, c2, TH1) == pytest.approx((m1, m2, m3))
    # and they are the leading minors of Q itself
    Q = q_matrix(k1, k2, k3, c1, c2, TH1)
    assert [np.linalg.det(Q[:i, :i]) for i in (1, 2, 3)] == pytest.approx([m1, m2, m3], rel=1e-9)
    cert = certify("absmc", g, TH1)
    assert cert.admissible and cert.q_min_eig == pytest.approx(np.linalg.eigvalsh(Q).min())


def test_paper_experimental_minors_values():
    # k1=240 k2=150 k3=60 c1=40 c2=80, th1=5.37143
    m1, m2, m3 = q_minors(240, 150, 60, 40, 80, TH1)
    assert m1 == 96240
    assert m2 == 240 * 150 + 240 * 60 * 6400 + 150 * 60 * 1600
    assert m3 == pytest.approx(240 * 150 * 60 + 240 * 60 * 80 * TH1 - 96240 * TH1**2 / 4)


def test_not_positive_definite_or_non_positive_gain_is_rejected():
    # a small k3 with a large c2 term in the 2-3 entry breaks definiteness
    tiny = dict(PAPER_EXPERIMENT_GAINS, k1=1e-3, k2=1e-3, k3=1e-3, c1=1e-3, c2=1e-3)
    cert = certify("absmc", tiny, TH1)
    assert not cert.admissible and cert.q_minors[2] <= 0 and "positive definite" in cert.reason
    neg = dict(PAPER_EXPERIMENT_GAINS, k2=-1.0)
    assert not certify("absmc", neg, TH1).admissible
    zero_b = dict(PAPER_EXPERIMENT_GAINS, b=0.0)
    assert not certify("absmc", zero_b, TH1).admissible
    assert certify("absmc", dict(PAPER_EXPERIMENT_GAINS, tau3=0.0), TH1).admissible


@pytest.mark.parametrize("gain, value", [("c1", 1e200), ("k3", 1e307), ("c2", 1e160)])
def test_gains_whose_q_overflows_are_out_of_range(gain, value):
    with pytest.raises(InvalidInput) as exc:
        certify("absmc", dict(PAPER_EXPERIMENT_GAINS, **{gain: value}), TH1)
    assert exc.value.field == "gains" and "out of range" in str(exc.value)
