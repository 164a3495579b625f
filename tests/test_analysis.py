"""Analysis of a fixed gain: pole sweep, margins (cross-checked with python-control), quadratic stability."""

from __future__ import annotations

import control
import numpy as np
import pytest

from rig.design import design_lmi, lqr_gain
from rig.design.analysis import analyze_gain, check_certificate, loop_margins, sweep_grid
from rig.design.lmi import DEFAULT_SCALING
from rig.errors import RigInputError
from rig.model import physical_model
from rig.params import PAPER_GAIN, Config, Interval, PlantParams

PAPER = np.array(PAPER_GAIN)


def _max_re(A: np.ndarray) -> float:
    return float(np.max(np.linalg.eigvals(A).real))


@pytest.fixture(scope="module")
def paper_analysis():
    return analyze_gain(PAPER, Config())


@pytest.fixture(scope="module")
def lmi_design():
    return design_lmi(Config(), check_sensitivity=False)


def test_paper_gain_is_stable_at_every_ks_but_not_quadratically_stable(paper_analysis) -> None:
    a = paper_analysis
    assert a.sweep.n_points >= 1000
    assert a.stable_everywhere and a.max_real_pole < 0
    # independent dense check
    for ks in np.linspace(135, 450, 700):
        m = physical_model(PlantParams(K_s=ks))
        assert _max_re(m.A - m.B @ PAPER[None, :]) < 0
    assert a.quadratic is not None and a.quadratic.stable is False
    assert a.quadratic.decay_margin < 0
    assert a.certified is False
    assert a.to_dict()["quadratically_stable"] is False


def test_paper_gain_upper_gain_margin_at_ks_135(paper_analysis) -> None:
    v135 = next(v for v in paper_analysis.vertices if v.ks == 135.0)
    gm = v135.margins.gain_margin_high
    assert gm == pytest.approx(1.78, abs=0.01)
    # the definition itself: stable just below the factor, unstable just above
    m = physical_model(PlantParams(K_s=135.0))
    BK = m.B @ PAPER[None, :]
    assert _max_re(m.A - 0.999 * gm * BK) < 0
    assert _max_re(m.A - 1.001 * gm * BK) > 0
    v450 = next(v for v in paper_analysis.vertices if v.ks == 450.0)
    assert v450.margins.gain_margin_high == pytest.approx(4.43, abs=0.01)


@pytest.mark.parametrize("name", ["paper", "lmi", "lqr"])
def test_nominal_margins_match_python_control(name: str, lmi_design) -> None:
    cfg = Config()
    K = {"paper": PAPER, "lmi": lmi_design.K, "lqr": lqr_gain(cfg)}[name]
    m = physical_model(cfg.plant)
    ours = loop_margins(m.A, m.B, K)
    loop = control.ss(m.A, m.B, K.reshape(1, -1), 0)
    gm, pm, _sm, wpc, wgc, _wms = control.stability_margins(loop)
    assert ours.phase_margin_deg == pytest.approx(pm, abs=1e-3)
    assert ours.crossover_rad_s == pytest.approx(wgc, rel=1e-6)
    if np.isfinite(ours.gain_margin_high):
        assert ours.gain_margin_high == pytest.approx(gm, rel=1e-6)
        assert ours.phase_crossover_rad_s == pytest.approx(wpc, rel=1e-6)
    else:
        # python-control reports the k -> 0 crossing of the open-loop integrator (or inf) here
        for k in (10.0, 1e2, 1e3, 1e4):
            assert _max_re(m.A - k * m.B @ K[None, :]) < 0


def test_delay_margin_is_where_a_delay_destabilises(paper_analysis) -> None:
    cfg = Config()
    m = physical_model(cfg.plant)
    dm = paper_analysis.nominal.margins.delay_margin_s
    assert 0.1 < dm < 1.0
    loop = control.ss(m.A, m.B, PAPER.reshape(1, -1), 0)
    for factor, stable in ((0.95, True), (1.05, False)):
        num, den = control.pade(factor * dm, 16)
        closed = control.feedback(loop * control.tf(num, den), 1)
        assert bool(np.max(np.real(control.poles(closed))) < 0) == stable


def test_lmi_gain_keeps_stability_for_large_loop_gain_and_has_good_phase_margin(lmi_design) -> None:
    a = analyze_gain(lmi_design.K, Config(), P_scaled=lmi_design.P_scaled)
    assert a.certified and a.quadratic is not None and a.quadratic.stable
    assert a.sweep.certificate_holds is True
    for v in a.vertices:
        assert v.margins.gain_margin_high == float("inf")
        assert v.margins.gain_margin_low == 0.0
        assert 75.0 < v.margins.phase_margin_deg < 100.0
        m = physical_model(PlantParams(K_s=v.ks))
        assert _max_re(m.A - 1e4 * m.B @ lmi_design.K[None, :]) < 0
    d = a.to_dict()
    assert {"ks", "gain_margin_low", "gain_margin_high", "phase_margin_deg", "delay_margin_s"} <= set(d["vertices"][0])
    assert d["vertices"][0]["gain_margin_high"] is None  # inf is not JSON: None means unbounded


def test_certificate_rejects_a_wrong_lyapunov_matrix(lmi_design) -> None:
    cfg = Config()
    verts = [(physical_model(PlantParams(K_s=ks)).A, physical_model(PlantParams(K_s=ks)).B) for ks in (135.0, 450.0)]
    good = check_certificate(lmi_design.K, lmi_design.P_scaled, verts, DEFAULT_SCALING)
    assert good.passed and good.worst_margin > 0
    assert not check_certificate(lmi_design.K, np.eye(4), verts, DEFAULT_SCALING).passed
    assert not check_certificate(PAPER, lmi_design.P_scaled, verts, DEFAULT_SCALING).passed
    assert not check_certificate(lmi_design.K, -lmi_design.P_scaled, verts, DEFAULT_SCALING).passed
    assert cfg.uncertainty["K_s"] == Interval(135.0, 450.0)


def test_unstable_gain_is_reported_unstable() -> None:
    a = analyze_gain(-PAPER, Config(), quadratic=False)
    assert not a.stable_everywhere and a.max_real_pole > 0
    assert all(not v.margins.stable for v in a.vertices)


def test_sweep_covers_two_parameters() -> None:
    grid = sweep_grid({"K_s": Interval(135, 450), "m_pc": Interval(0.5, 0.6)}, 2001)
    assert len(grid["K_s"]) == len(grid["m_pc"]) == 44
    assert grid["K_s"][0] == 135 and grid["K_s"][-1] == 450
    cfg = Config().with_uncertainty("m_pc", 0.5, 0.6)
    d = design_lmi(cfg, check_sensitivity=False)
    a = analyze_gain(d.K, cfg, P_scaled=d.P_scaled, quadratic=False)
    assert len(a.vertices) == 4 and a.sweep.n_points == 44 * 44
    assert a.stable_everywhere and a.sweep.certificate_holds is True


@pytest.mark.parametrize("K", [[1.0, 2.0, 3.0], [1.0, 2.0, float("nan"), 4.0]])
def test_bad_gain_is_rejected(K: list[float]) -> None:
    with pytest.raises(RigInputError):
        analyze_gain(K, Config())


def test_claimed_margins_hold_for_the_amplified_lqr_only(lmi_design) -> None:
    from rig.design import amplified_lqr_gain, prakash_margins

    cfg = Config()
    claimed = prakash_margins(cfg.design.beta)
    assert claimed["phase_margin_deg"] == pytest.approx(84.26, abs=0.01)  # eq. (33)
    m = physical_model(cfg.plant)
    alqr = loop_margins(m.A, m.B, amplified_lqr_gain(cfg))
    assert alqr.gain_margin_low <= claimed["gain_margin_low"]
    assert alqr.gain_margin_high == float("inf")
    assert alqr.phase_margin_deg >= claimed["phase_margin_deg"]
    # the robust LMI gain is not bound by them: at K_s = 135 its phase margin is below (33)
    m135 = physical_model(PlantParams(K_s=135.0))
    assert loop_margins(m135.A, m135.B, lmi_design.K).phase_margin_deg < claimed["phase_margin_deg"]
