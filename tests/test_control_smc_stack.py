"""State feedback, SMC via ALQR (eqs. 24, 25, 29 in discrete time), the switch-off band, ControlStack."""

from __future__ import annotations

import numpy as np
import pytest

from rig.control.feedback import StateFeedback
from rig.control.smc import BAND_EXIT_FACTOR, SlidingModeController
from rig.control.stack import ControllerSpec, build_stack
from rig.errors import RigInputError
from rig.model import physical_model
from rig.params import PAPER_GAIN, Config, DesignParams
from rig.sim.plant import Plant, SimSettings, zoh
from rig.sim.runner import simulate

CONFIG = Config()
MODEL = physical_model(CONFIG.plant)
K = np.array(PAPER_GAIN)
REF = np.array([0.1, 0.1, 0.0, 0.0])


def test_state_feedback_is_minus_k_times_the_error_with_a_limit() -> None:
    ctl = StateFeedback(K, u_max=6.0)
    x = np.array([0.05, 0.02, 0.1, -0.1])
    out = ctl.step(x, REF)
    expected = float(-K @ (x - REF))
    assert out.feedback == pytest.approx(expected)
    assert out.voltage == pytest.approx(expected) and not out.saturated
    big = ctl.step(np.array([-1.0, 0.1, 0.0, 0.0]), REF)
    assert big.voltage == -6.0 and big.saturated and big.voltage_cmd < -6.0
    assert big.smc == 0.0 and big.sliding == 0.0 and not big.smc_active


def test_smc_term_is_minus_q_sat_of_the_discrete_integral_surface() -> None:
    # Omega_k = Xi (e_k - e_0) - Xi (Phi_cl - I) sum_{j<k} e_j (eq. 24 in discrete time), u = -K e - q sat(Omega, v)
    T, q = 1e-3, 3.0
    Xi = np.array(DesignParams().Xi)
    Phi, Gam = zoh(MODEL.A, MODEL.B, T)
    Phi_cl = Phi - np.outer(Gam[:, 0], K)
    rng = np.random.default_rng(5)
    errors = rng.normal(0.0, 0.01, (50, 4))
    for v in (1e-6, 1e3):
        smc = SlidingModeController(K, Xi, MODEL, T, q=q, boundary_layer=v)
        total = np.zeros(4)
        for k, e in enumerate(errors):
            out = smc.step(REF + e, REF)
            omega = float(Xi @ (e - errors[0]) - Xi @ (Phi_cl - np.eye(4)) @ total)
            total += e
            assert out.sliding == pytest.approx(omega, abs=1e-9), k
            assert out.smc == pytest.approx(-q * np.clip(omega / v, -1.0, 1.0), abs=1e-9)
            assert out.feedback == pytest.approx(float(-K @ e))
            assert out.voltage_cmd == pytest.approx(out.feedback + out.smc)


def test_in_the_ideal_plant_the_smc_term_chatters_within_one_switching_step() -> None:
    # In exact arithmetic the discrete surface is invariant along the nominal closed loop (Omega = 0).
    # With Table 2's v = 1e-6, one tick of the switching term moves Omega by |Xi Gam| q ~ 0.45,
    # 4.5e5 times the layer, so rounding errors start a chatter at the sampling rate. Omega stays
    # within that one step of 0, and the positions stay within a fraction of a mm of linear theory.
    ideal = SimSettings.ideal()
    lin_stack = build_stack(ControllerSpec(gain="paper", smc=False), CONFIG)
    smc_stack = build_stack(ControllerSpec(gain="paper", smc=True), CONFIG)
    lin = simulate(lin_stack, CONFIG.plant, ideal, 0.1, 3.0, ideal=True)
    smc = simulate(smc_stack, CONFIG.plant, ideal, 0.1, 3.0, ideal=True)
    _, Gam = zoh(MODEL.A, MODEL.B, 1e-3)
    step = abs(float(smc_stack.Xi @ Gam[:, 0])) * 3.0
    assert np.max(np.abs(smc.sliding)) <= 1.01 * step
    assert np.max(np.abs(smc.position - lin.position)) < 0.5e-3
    assert np.max(np.abs(lin.smc)) == 0.0


def test_switch_off_band_with_hysteresis() -> None:
    band = 2e-3
    smc = SlidingModeController(K, DesignParams().Xi, MODEL, 1e-3, band_m=band)
    assert smc.band_exit_m == pytest.approx(BAND_EXIT_FACTOR * band)

    def at(e_ac: float, e_pc: float) -> bool:
        return smc.step(REF + np.array([e_ac, e_pc, 0.0, 0.0]), REF).smc_active

    assert at(0.05, 0.05)  # far away: on
    assert at(0.0015, 0.003)  # one cart still outside the band: on
    assert not at(0.0015, -0.0019)  # both inside: off
    assert not at(0.003, 0.0)  # between band and exit: stays off (no toggling)
    assert not at(-0.0039, 0.0039)
    out = smc.step(REF + np.array([0.0041, 0.0, 0.0, 0.0]), REF)
    assert out.smc_active  # beyond the exit: back on, with the surface restarted here
    assert out.sliding == 0.0
    with pytest.raises(RigInputError, match="band"):
        SlidingModeController(K, DesignParams().Xi, MODEL, 1e-3, band_m=-1.0)


def test_a_new_reference_restarts_the_surface() -> None:
    smc = SlidingModeController(K, DesignParams().Xi, MODEL, 1e-3)
    x = np.array([0.02, 0.01, 0.0, 0.0])
    smc.step(np.zeros(4), REF)
    assert smc.step(x, REF).sliding != 0.0
    new_ref = np.array([0.0, 0.0, 0.0, 0.0])
    assert smc.step(x, new_ref).sliding == 0.0


def test_build_stack_matches_xi_and_warns_for_table_2_xi_with_the_lmi_gain() -> None:
    matched = build_stack(ControllerSpec(gain="lmi", smc=True, xi="matched"), CONFIG)
    assert matched.warnings == [] and abs(matched.stall_factor) < 1e-9
    paper_xi = build_stack(ControllerSpec(gain="lmi", smc=True, xi="paper"), CONFIG)
    assert paper_xi.stall_factor == pytest.approx(-15.3, abs=0.1)
    assert len(paper_xi.warnings) == 1 and "stall factor" in paper_xi.warnings[0]
    assert np.allclose(paper_xi.Xi, DesignParams().Xi)
    own = build_stack(ControllerSpec(gain="paper", smc=True, xi="paper"), CONFIG)
    assert own.warnings == []  # 0.16 < 1: Table 2's Xi suits the paper's gain
    attrs = matched.attrs()
    for key in ("gain", "controller", "xi", "stall_factor", "q_v", "boundary_layer", "estimator", "warnings"):
        assert key in attrs
    assert attrs["controller"] == "smc-alqr"


def test_controller_spec_rejects_bad_inputs() -> None:
    with pytest.raises(RigInputError, match="rate"):
        ControllerSpec(rate_hz=0.0)
    with pytest.raises(RigInputError, match="estimator"):
        ControllerSpec(estimator="magic")
    with pytest.raises(RigInputError, match="xi"):
        ControllerSpec(xi="tuned")
    with pytest.raises(RigInputError, match="4 entries"):
        ControllerSpec(gain=(1.0, 2.0, 3.0))
    with pytest.raises(RigInputError):
        build_stack(ControllerSpec(gain="hinf"), CONFIG)


@pytest.mark.parametrize("estimator", ["derivative", "kalman"])
def test_the_per_tick_stack_on_plant_is_the_same_computation_as_the_fast_runner(estimator: str) -> None:
    # One implementation: ControlStack.step + Plant.advance reproduce rig.sim.runner.simulate.
    spec = ControllerSpec(gain="lmi", smc=True, estimator=estimator)
    settings = SimSettings()
    fast = simulate(build_stack(spec, CONFIG), CONFIG.plant, settings, 0.1, 2.0)
    stack = build_stack(spec, CONFIG)
    plant = Plant(CONFIG.plant, settings)
    stack.reset()
    positions, voltages = [], []
    for _ in range(2000):
        positions.append(plant.true_state[:2])
        x_est, out = stack.step(plant.counts(), 0.1)
        voltages.append(out.voltage)
        plant.advance(out.voltage, stack.period_s)
    assert np.max(np.abs(np.array(positions) - fast.position)) < 1e-9
    assert np.max(np.abs(np.array(voltages) - fast.voltage_out)) < 1e-6
    assert np.allclose(x_est, fast.state_est[-1])
