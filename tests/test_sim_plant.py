"""The nonlinear plant (rig.sim.plant): stick-slip friction, imperfections, integration, determinism."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from rig.errors import RigInputError
from rig.model import physical_model
from rig.params import ENCODER_M_PER_COUNT, MOTOR_INDUCTANCE_H, PlantParams
from rig.sim.plant import DEFAULT_STEP_S, Plant, SimSettings, zoh

P = PlantParams()
FORCE_PER_VOLT = P.motor_force_per_volt  # N/V at standstill, about 1.72


def run(plant: Plant, voltage: float, seconds: float, period: float = 1e-3) -> np.ndarray:
    """Hold ``voltage`` for ``seconds``; the true states after each period."""
    out = []
    for _ in range(round(seconds / period)):
        plant.advance(voltage, period)
        out.append(plant.true_state)
    return np.array(out)


def test_stiction_holds_both_carts_exactly_still_below_breakaway() -> None:
    # 0.5 V gives 0.86 N on the active cart, below its 1.0 N breakaway: no motion at all, ever.
    plant = Plant(P, SimSettings())
    states = run(plant, 0.5, 2.0)
    assert np.all(states == 0.0)
    assert plant.stuck == (True, True)


def test_breakaway_above_the_static_level_then_sliding_friction() -> None:
    # 0.7 V (1.2 N) breaks the active cart loose; the passive cart follows through the spring.
    plant = Plant(P, SimSettings())
    states = run(plant, 0.7, 2.0)
    assert states[-1, 0] > 1e-3
    assert plant.stuck[0] is False or states[-1, 2] == 0.0


def test_stiction_higher_than_coulomb_holds_until_breakaway() -> None:
    # breakaway 1.5 N, Coulomb 1.0 N: 0.8 V (1.37 N) holds; 0.9 V (1.55 N) moves.
    settings = SimSettings(breakaway_active_n=1.5)
    held = Plant(P, settings)
    assert np.all(run(held, 0.8, 1.0) == 0.0)
    moved = Plant(P, settings)
    assert run(moved, 0.9, 1.0)[-1, 0] > 1e-4


def test_a_moving_cart_stops_and_stays_stopped_without_chattering() -> None:
    # Push, then drop to 0 V: the carts come to rest and every later velocity is exactly 0
    # (an explicit Coulomb step would flip the sign of v every step instead).
    plant = Plant(P, SimSettings())
    run(plant, 3.0, 0.3)
    after = run(plant, 0.0, 3.0)
    at_rest = np.flatnonzero(np.all(after[:, 2:4] == 0.0, axis=1))
    assert at_rest.size > 0
    first = at_rest[0]
    assert np.all(after[first:, 2:4] == 0.0)
    assert np.all(after[first:, :2] == after[first, :2])
    assert plant.stuck == (True, True)


def test_without_friction_the_plant_is_the_exact_linear_zoh_model() -> None:
    settings = SimSettings.ideal()
    plant = Plant(P, settings)
    model = physical_model(P)
    Phi, Gam = zoh(model.A, model.B, 1e-3)
    x = np.zeros(4)
    rng = np.random.default_rng(1)
    for v in rng.uniform(-4, 4, 2000):
        plant.advance(float(v), 1e-3)
        x = Phi @ x + Gam[:, 0] * v
    assert np.max(np.abs(plant.true_state - x)) < 1e-12


def _open_loop_trajectory(step_s: float) -> np.ndarray:
    """3 s of a voltage that makes the carts stick and slip several times, sampled at 1 kHz."""
    plant = Plant(P, SimSettings(step_s=step_s))
    out = []
    for k in range(3000):
        t = k * 1e-3
        v = 3.0 * math.sin(2 * math.pi * 0.7 * t) + (1.0 if t < 1 else -0.5)
        plant.advance(v, 1e-3)
        out.append(plant.true_state[:2])
    return np.array(out)


def test_integration_converges_as_the_step_shrinks() -> None:
    # Method: exact ZOH exponential of the linear part per sub-step + implicit stick-slip friction.
    # The only step-size error is where a cart stops or starts; it shrinks with the step and at
    # the default step (0.25 ms) is far below one encoder count (22.7 um).
    reference = _open_loop_trajectory(1e-3 / 128)
    errors = {n: float(np.max(np.abs(_open_loop_trajectory(1e-3 / n) - reference))) for n in (1, 4, 32)}
    assert errors[32] < errors[4] < errors[1]
    assert errors[1] / errors[32] > 5
    default_error = float(np.max(np.abs(_open_loop_trajectory(DEFAULT_STEP_S) - reference)))
    assert default_error < 0.25 * ENCODER_M_PER_COUNT


def test_counts_are_quantised_and_noise_is_deterministic_under_a_seed() -> None:
    quiet = Plant(P, SimSettings.ideal(), seed=0)
    quiet.reset(np.array([0.1, -0.05, 0.0, 0.0]))
    assert quiet.counts() == (math.floor(0.1 / ENCODER_M_PER_COUNT), math.floor(-0.05 / ENCODER_M_PER_COUNT))
    noisy = replace(SimSettings(), noise_std_m=50e-6)
    a, b, c = Plant(P, noisy, seed=7), Plant(P, noisy, seed=7), Plant(P, noisy, seed=8)
    ra = [a.counts() for _ in range(50)]
    assert ra == [b.counts() for _ in range(50)]
    assert ra != [c.counts() for _ in range(50)]
    assert len(set(ra)) > 1
    a.reset()
    assert [a.counts() for _ in range(50)] == ra


def test_voltage_saturation_delay_and_applied_voltage() -> None:
    plant = Plant(P, SimSettings(voltage_limit_v=6.0))
    plant.advance(9.0, 1e-3)
    assert plant.applied_voltage == 6.0
    delayed = Plant(P, SimSettings(input_delay_s=2e-3, coulomb_active_n=0.0, coulomb_passive_n=0.0))
    delayed.advance(3.0, 1e-3)
    assert delayed.applied_voltage == 0.0 and np.all(delayed.true_state == 0.0)
    delayed.advance(3.0, 1e-3)
    assert delayed.applied_voltage == 0.0
    delayed.advance(3.0, 1e-3)
    assert delayed.applied_voltage == 3.0
    assert delayed.true_state[2] > 0.0


def test_motor_electrics_current_settles_to_the_resistive_value() -> None:
    # L/R = 69 us: after 5 ms at standstill (held by stiction) the current is V/R.
    plant = Plant(P, SimSettings(coulomb_active_n=5.0))
    plant.advance(2.0, 5e-3)
    assert plant.current_a == pytest.approx(2.0 / P.R_m, rel=1e-6)
    assert plant.settings.inductance_h == MOTOR_INDUCTANCE_H
    # with the electrics, the response differs from the algebraic-current model only by a tiny lag
    with_l = Plant(P, SimSettings.ideal())
    electrics = replace(SimSettings.ideal(), motor_electrics=True)
    lag = Plant(P, electrics)
    for _ in range(200):
        with_l.advance(2.0, 1e-3)
        lag.advance(2.0, 1e-3)
    gap = np.abs(with_l.true_state[:2] - lag.true_state[:2]).max()
    assert 0 < gap < 1e-4


def test_end_stops_hold_the_carts_on_the_track() -> None:
    plant = Plant(P, SimSettings(voltage_limit_v=None, end_stop_m=0.2))
    run(plant, 6.0, 3.0)
    x = plant.true_state
    assert x[0] == pytest.approx(0.2) and x[1] <= 0.2
    assert x[2] == 0.0


def test_disturbance_force_moves_a_free_cart() -> None:
    plant = Plant(P, replace(SimSettings.ideal(), disturbance_n=(0.0, 1.0)))
    run(plant, 0.0, 0.5)
    assert plant.true_state[1] > 1e-3


def test_reset_time_and_bad_inputs() -> None:
    plant = Plant(P, SimSettings())
    plant.advance(1.0, 0.01)
    assert plant.time_s == pytest.approx(0.01)
    plant.reset()
    assert plant.time_s == 0.0 and np.all(plant.true_state == 0.0) and plant.applied_voltage == 0.0
    with pytest.raises(RigInputError, match="duration_s"):
        plant.advance(1.0, -1e-3)
    with pytest.raises(RigInputError, match="voltage"):
        plant.advance(float("nan"), 1e-3)
    with pytest.raises(RigInputError, match="breakaway"):
        SimSettings(breakaway_passive_n=0.1)
    with pytest.raises(RigInputError, match="step_s"):
        SimSettings(step_s=0.0)
    with pytest.raises(RigInputError, match="initial state"):
        plant.reset(np.zeros(3))


def test_a_duration_that_is_not_a_whole_number_of_steps_is_integrated_exactly() -> None:
    a = Plant(P, SimSettings.ideal())
    b = Plant(P, SimSettings.ideal())
    a.advance(2.0, 1.3e-3)
    for _ in range(13):
        b.advance(2.0, 1e-4)
    assert np.max(np.abs(a.true_state - b.true_state)) < 1e-12
