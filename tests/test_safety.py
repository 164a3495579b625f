"""The safety supervisor: every limit trips with a reason naming it, latches, and only reset clears it."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from rig.errors import RigInputError
from rig.params import ENCODER_M_PER_COUNT
from rig.runtime.safety import HostWatchdog, SafetyLimits, SafetySupervisor

M = ENCODER_M_PER_COUNT


def counts_at(x_ac_m: float, x_pc_m: float) -> tuple[int, int]:
    return round(x_ac_m / M), round(x_pc_m / M)


def armed(limits: SafetyLimits | None = None, rate_hz: float = 1000.0) -> SafetySupervisor:
    sup = SafetySupervisor(limits or SafetyLimits(), rate_hz=rate_hz)
    sup.begin_run()
    return sup


def tick(sup: SafetySupervisor, k: int, x: list[float], u: float) -> float:
    c = counts_at(x[0], x[1])
    return sup.check(k, k, c, np.asarray(x, dtype=float), u)


def test_voltage_is_clamped_not_tripped() -> None:
    sup = armed()
    assert tick(sup, 0, [0.0, 0.0, 0.0, 0.0], 9.0) == 6.0
    assert tick(sup, 1, [0.0, 0.0, 0.0, 0.0], -7.5) == -6.0
    assert tick(sup, 2, [0.0, 0.0, 0.0, 0.0], 1.25) == 1.25
    assert not sup.faulted


@pytest.mark.parametrize(
    ("state", "u", "limit_words"),
    [
        ([0.301, 0.0, 0.0, 0.0], 1.0, "travel limit: active cart"),
        ([0.0, -0.305, 0.0, 0.0], 1.0, "travel limit: passive cart"),
        ([0.0, 0.0, 1.2, 0.0], 1.0, "speed limit: active cart"),
        ([0.0, 0.0, 0.0, -1.01], 1.0, "speed limit: passive cart"),
        ([0.0, 0.0, math.nan, 0.0], 1.0, "NaN/inf guard: state estimate"),
        ([0.0, 0.0, 0.0, 0.0], math.inf, "NaN/inf guard: voltage command"),
    ],
)
def test_each_limit_trips_to_zero_volts_with_a_reason_naming_it(state: list[float], u: float, limit_words: str) -> None:
    sup = armed()
    assert tick(sup, 0, [0.0, 0.0, 0.0, 0.0], 2.0) == 2.0
    # counts that agree with the estimated positions
    c = counts_at(state[0], state[1]) if "travel" in limit_words else (0, 0)
    sup._last_counts = c  # the previous sample was here: no encoder jump
    assert sup.check(1, 1, c, np.asarray(state), u) == 0.0
    assert sup.faulted and not sup.armed
    assert sup.fault_reason is not None and sup.fault_reason.startswith(limit_words)
    assert sup.trip_tick == 1
    # latched: good ticks stay at 0 V
    assert tick(sup, 2, [0.0, 0.0, 0.0, 0.0], 2.0) == 0.0
    assert sup.fault_reason.startswith(limit_words)


def test_travel_limit_is_settable_within_the_track() -> None:
    sup = armed(SafetyLimits(travel_limit_m=0.35))
    assert tick(sup, 0, [0.34, 0.0, 0.0, 0.0], 1.0) == 1.0
    with pytest.raises(RigInputError, match=r"0\.407"):
        SafetyLimits(travel_limit_m=0.5)
    with pytest.raises(RigInputError):
        SafetyLimits(travel_limit_m=0.0)


def test_encoder_jump_trips_estimator_sanity() -> None:
    sup = armed()
    assert tick(sup, 0, [0.0, 0.0, 0.0, 0.0], 1.0) == 1.0
    # 10 mm in one 1 ms period is 10 m/s: a glitch, not a motion
    c = counts_at(0.0, 0.01)
    assert sup.check(1, 1, c, np.array([0.0, 0.01, 0.0, 0.0]), 1.0) == 0.0
    assert sup.fault_reason is not None and "estimator sanity: encoder jump on the passive cart" in sup.fault_reason


def test_a_real_motion_over_a_sequence_gap_is_not_a_jump() -> None:
    sup = armed()
    tick(sup, 0, [0.0, 0.0, 0.0, 0.0], 1.0)
    # 4 mm after 10 lost periods (10 ms): 0.4 m/s
    c = counts_at(0.004, 0.0)
    assert sup.check(1, 10, c, np.array([0.004, 0.0, 0.4, 0.0]), 1.0) == 1.0
    assert not sup.faulted


def test_estimate_far_from_encoder_trips() -> None:
    sup = armed()
    assert sup.check(0, 0, (0, 0), np.array([0.05, 0.0, 0.0, 0.0]), 1.0) == 0.0
    assert sup.fault_reason is not None and "estimator sanity: active cart estimate" in sup.fault_reason


def test_reset_clears_only_when_asked_and_a_faulted_supervisor_refuses_a_run() -> None:
    sup = armed()
    sup.estop()
    assert sup.fault_reason is not None and sup.fault_reason.startswith("e-stop")
    with pytest.raises(RigInputError, match="reset"):
        sup.begin_run()
    sup.reset()
    assert not sup.faulted
    sup.begin_run()
    assert tick(sup, 0, [0.0, 0.0, 0.0, 0.0], 1.0) == 1.0


def test_first_reason_wins() -> None:
    sup = armed()
    assert sup.trip("travel limit: first")
    assert not sup.trip("speed limit: second")
    assert sup.fault_reason == "travel limit: first"


def test_disarmed_supervisor_outputs_zero_without_a_fault() -> None:
    sup = SafetySupervisor()
    assert tick(sup, 0, [0.0, 0.0, 0.0, 0.0], 3.0) == 0.0
    assert not sup.faulted


def test_deadline_miss_budget_in_a_row_and_over_the_window() -> None:
    sup = armed(SafetyLimits(max_miss_s=0.05, miss_budget_fraction=0.1), rate_hz=1000.0)
    sup.note_missed_periods(10, 50)  # exactly the budget in a row: allowed
    assert not sup.faulted
    sup.note_missed_periods(20, 51)
    assert sup.fault_reason is not None and "deadline-miss budget: 51 periods missed in a row" in sup.fault_reason

    sup = armed(SafetyLimits(max_miss_s=0.05, miss_budget_fraction=0.1), rate_hz=1000.0)
    for k in range(0, 2000, 100):  # 5 per 100 ticks: 50 per second, half the budget
        sup.note_missed_periods(k, 5)
    assert not sup.faulted
    for k in range(2000, 2500, 10):  # now 5 per 10 ticks
        sup.note_missed_periods(k, 5)
    assert sup.fault_reason is not None and "in the last 1 s" in sup.fault_reason


def test_host_watchdog_trips_and_disarms_when_the_control_thread_stalls() -> None:
    sup = armed()
    disarmed = threading.Event()
    dog = HostWatchdog(sup, timeout_s=0.05, on_timeout=disarmed.set)
    dog.start()
    try:
        # never fed again: the watchdog must fire (waits are bounded, no timing asserted)
        assert disarmed.wait(10.0)
    finally:
        dog.stop()
    assert sup.fault_reason is not None and sup.fault_reason.startswith("host watchdog")


def test_host_watchdog_stays_quiet_while_fed() -> None:
    sup = armed()
    dog = HostWatchdog(sup, timeout_s=5.0)
    dog.start()
    for _ in range(100):
        dog.feed()
    dog.stop()
    assert not sup.faulted


def test_limits_reject_nonsense() -> None:
    with pytest.raises(RigInputError, match="speed_limit_m_s"):
        SafetyLimits(speed_limit_m_s=-1.0)
    with pytest.raises(RigInputError, match="miss_budget_fraction"):
        SafetyLimits(miss_budget_fraction=0.0)
