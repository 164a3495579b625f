"""The ALQR design by LMI (eq. 13) and the Riccati baselines, on the data of Tables 1 and 2.

The checks here recompute what matters with plain numpy (closed-loop poles,
Lyapunov inequalities, simulated input peaks) instead of trusting the
design's own report.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

import rig.design.lmi as lmi
from rig.design import amplified_lqr_gain, design_lmi, lqr_gain, resolve_gain
from rig.design.gains import cached_lmi_design
from rig.errors import DesignNotCertifiedError, RigInputError
from rig.model import physical_model
from rig.params import PAPER_GAIN, Config, DesignParams, PlantParams


def _closed_loop(K: np.ndarray, **plant: float) -> np.ndarray:
    m = physical_model(PlantParams(**plant))
    return m.A - m.B @ np.asarray(K).reshape(1, -1)


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(b))


@pytest.fixture(scope="module")
def paper_design() -> lmi.DesignResult:
    return design_lmi(Config())


def test_tables_design_is_optimal_and_certified(paper_design: lmi.DesignResult) -> None:
    d = paper_design
    assert d.status == "optimal"
    assert d.solver == "CLARABEL"
    assert d.certified and d.certificate.passed
    assert d.eps == 0.1 and d.scaling == (0.1, 0.1, 1.0, 1.0)
    assert d.K.shape == (4,)
    # independent check in physical coordinates: P > 0 and every vertex Lyapunov inequality < 0
    assert np.linalg.eigvalsh(d.P)[0] > 0
    for ks in (135.0, 450.0):
        Acl = _closed_loop(d.K, K_s=ks)
        assert np.linalg.eigvalsh(Acl @ d.P + d.P @ Acl.T)[-1] < 0
    assert d.certificate.worst_margin > 0
    assert d.solve_time_s > 0
    assert d.cost > 0


def test_every_pole_over_the_interval_is_stable(paper_design: lmi.DesignResult) -> None:
    worst = max(
        np.max(np.linalg.eigvals(_closed_loop(paper_design.K, K_s=ks)).real) for ks in np.linspace(135, 450, 1000)
    )
    assert worst < 0


def test_clarabel_and_scs_agree_within_one_percent(paper_design: lmi.DesignResult) -> None:
    scs = design_lmi(Config(), solver="SCS", check_sensitivity=False)
    assert scs.solver == "SCS"
    assert scs.certified
    assert _rel(scs.K, paper_design.K) < 0.01


def test_literal_form_gain_does_not_depend_on_beta(paper_design: lmi.DesignResult) -> None:
    cfg = Config(design=DesignParams(beta=1.0))
    d1 = design_lmi(cfg, check_sensitivity=False)
    assert paper_design.beta == 0.2 and d1.beta == 1.0
    assert _rel(d1.K, paper_design.K) < 1e-3


def test_amplified_form_is_robust_gain_over_beta_and_certified(paper_design: lmi.DesignResult) -> None:
    amp = design_lmi(Config(), form="amplified", check_sensitivity=False)
    assert amp.form == "amplified"
    assert _rel(amp.K, paper_design.K / 0.2) < 1e-3
    for ks in (135.0, 450.0):
        Acl = _closed_loop(amp.K, K_s=ks)
        assert np.linalg.eigvalsh(Acl @ amp.P + amp.P @ Acl.T)[-1] < 0


def test_eps_is_settable_and_sensitivity_is_reported(paper_design: lmi.DesignResult) -> None:
    assert paper_design.eps_sensitivity is not None
    assert 0 < paper_design.eps_sensitivity < 0.05
    half = design_lmi(Config(), eps=0.05, check_sensitivity=False)
    assert half.eps == 0.05
    scale = np.array(paper_design.scaling)  # the sensitivity is measured in scaled coordinates
    assert _rel(half.K * scale, paper_design.K * scale) == pytest.approx(paper_design.eps_sensitivity, rel=1e-3)


def test_ill_conditioned_design_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(lmi, "MAX_EPS_SENSITIVITY", 1e-6)
    with pytest.raises(DesignNotCertifiedError, match="ill-conditioned"):
        design_lmi(Config())


def test_infeasible_design_is_refused() -> None:
    cfg = Config().with_uncertainty("K_s", 1.0, 1e6)
    with pytest.raises(DesignNotCertifiedError):
        design_lmi(cfg, check_sensitivity=False)


def test_input_constraint_bounds_the_voltage_along_the_motion() -> None:
    u_max = 6.0
    d = design_lmi(Config(), u_max=u_max, check_sensitivity=False)
    assert d.certified and d.input_bound_v is not None and d.input_bound_v <= u_max * (1 + 1e-6)
    x0 = np.array(d.x0)
    worst = 0.0
    for ks in (135.0, 142.0, 450.0):
        Acl = _closed_loop(d.K, K_s=ks)
        for t in np.linspace(0.0, 5.0, 501):
            worst = max(worst, abs(float(d.K @ scipy.linalg.expm(Acl * t) @ x0)))
    assert worst <= u_max


def test_decay_rate_moves_every_pole_left_of_minus_alpha() -> None:
    alpha = 1.0
    d = design_lmi(Config(), alpha=alpha, check_sensitivity=False)
    for ks in np.linspace(135, 450, 50):
        assert np.max(np.linalg.eigvals(_closed_loop(d.K, K_s=ks)).real) < -alpha


def test_two_uncertain_parameters_give_four_certified_vertices() -> None:
    cfg = Config().with_uncertainty("m_pc", 0.5, 0.6)
    d = design_lmi(cfg, check_sensitivity=False)
    assert len(d.vertex_values) == 4
    assert d.certified and len(d.certificate.vertices) == 4
    for v in d.vertex_values:
        Acl = _closed_loop(d.K, K_s=v["K_s"], m_pc=v["m_pc"])
        assert np.linalg.eigvalsh(Acl @ d.P + d.P @ Acl.T)[-1] < 0


@pytest.mark.parametrize(
    ("kwargs", "word"),
    [
        ({"solver": "MOSEK"}, "solver"),
        ({"form": "boosted"}, "form"),
        ({"eps": 0.0}, "eps"),
        ({"u_max": -6.0}, "u_max"),
        ({"alpha": float("nan")}, "alpha"),
        ({"scaling": (0.1, 0.1, 1.0)}, "scaling"),
    ],
)
def test_bad_options_are_rejected(kwargs: dict, word: str) -> None:
    with pytest.raises(RigInputError, match=word):
        design_lmi(Config(), **kwargs)


def test_lqr_solves_the_riccati_equation() -> None:
    cfg = Config()
    K = lqr_gain(cfg)
    m = physical_model(cfg.plant)
    Q = np.diag(cfg.design.Q)
    P = scipy.linalg.solve_continuous_are(m.A, m.B, Q, np.array([[cfg.design.R]]))
    residual = m.A.T @ P + P @ m.A - P @ m.B @ m.B.T @ P / cfg.design.R + Q
    assert np.max(np.abs(residual)) < 1e-6 * np.max(np.abs(Q))
    assert np.allclose(K, (m.B.T @ P).ravel() / cfg.design.R)
    assert np.max(np.linalg.eigvals(m.A - m.B @ K[None, :]).real) < 0
    assert np.allclose(amplified_lqr_gain(cfg), K / cfg.design.beta)


def test_resolve_gain_names_numbers_and_cache() -> None:
    cfg = Config()
    lmi_choice = resolve_gain("lmi", cfg)
    assert lmi_choice.name == "lmi" and lmi_choice.design is not None
    assert cached_lmi_design(cfg) is lmi_choice.design  # computed once per config
    assert resolve_gain("LMI", cfg).design is lmi_choice.design
    assert np.allclose(resolve_gain("paper", cfg).K, PAPER_GAIN)
    assert resolve_gain("lqr", cfg).name == "lqr"
    user = resolve_gain("1, -2, 3.5, 4e-1", cfg)
    assert user.name == "user" and np.allclose(user.K, [1, -2, 3.5, 0.4])
    assert np.allclose(resolve_gain([1.0, 2.0, 3.0, 4.0], cfg).K, [1, 2, 3, 4])
    d = lmi_choice.to_dict()
    assert d["name"] == "lmi" and d["certified"] is True and len(d["K"]) == 4


@pytest.mark.parametrize("spec", ["fancy", "1,2,3", "1,2,3,4,5", "1,2,x,4", "1,2,inf,4", [1.0, True, 2.0, 3.0]])
def test_resolve_gain_rejects_bad_specs(spec: object) -> None:
    with pytest.raises(RigInputError):
        resolve_gain(spec, Config())  # type: ignore[arg-type]


def test_amplified_gain_that_breaks_the_input_bound_is_refused() -> None:
    with pytest.raises(DesignNotCertifiedError, match="u_max"):
        design_lmi(Config(), form="amplified", u_max=6.0, check_sensitivity=False)


def test_concurrent_designs_share_the_cached_problem_safely(paper_design: lmi.DesignResult) -> None:
    from concurrent.futures import ThreadPoolExecutor

    configs = [Config(), Config().with_uncertainty("K_s", 135.0, 300.0)] * 4
    with ThreadPoolExecutor(max_workers=4) as pool:
        results = list(pool.map(lambda c: design_lmi(c, check_sensitivity=False), configs))
    narrow = design_lmi(configs[1], check_sensitivity=False)
    for cfg, r in zip(configs, results, strict=True):
        expected = paper_design.K if cfg.uncertainty["K_s"].hi == 450.0 else narrow.K
        assert _rel(r.K, expected) < 1e-4  # solver tolerance; mixed-up parameters would be far off
    assert _rel(narrow.K, paper_design.K) > 1e-3  # the two problems really differ


def test_without_uncertainty_the_lmi_recovers_the_riccati_lqr_gain() -> None:
    # with one vertex and W > 0 the minimum of (13) is the LQR cost for every W, reached by the Riccati gain
    cfg = Config(uncertainty={})
    d = design_lmi(cfg, check_sensitivity=False)
    assert len(d.vertex_values) == 1
    assert _rel(d.K, lqr_gain(cfg)) < 1e-3
