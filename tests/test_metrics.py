"""rig.metrics.step_metrics on signals whose figures are known by construction."""

from __future__ import annotations

import numpy as np
import pytest

from rig.metrics import result_json, sign_changes, step_metrics

T = 1e-3
TIME = np.arange(5000) * T


def second_order(zeta: float, wn: float, reference: float) -> np.ndarray:
    """Unit-step response of wn^2 / (s^2 + 2 zeta wn s + wn^2), scaled to ``reference``."""
    wd = wn * np.sqrt(1 - zeta**2)
    phi = np.arccos(zeta)
    return reference * (1 - np.exp(-zeta * wn * TIME) * np.sin(wd * TIME + phi) / np.sqrt(1 - zeta**2))


def test_overshoot_and_rise_of_a_known_second_order_response() -> None:
    zeta, wn, ref = 0.36, 4.0, 0.1
    y = second_order(zeta, wn, ref)
    m = step_metrics(TIME, np.column_stack([y, y]), ref, np.zeros_like(TIME))
    expected_os = 100 * np.exp(-zeta * np.pi / np.sqrt(1 - zeta**2))  # about 30 %
    wd = wn * np.sqrt(1 - zeta**2)
    expected_rise = (np.pi - np.arccos(zeta)) / wd  # first time y = ref
    for cart in ("active", "passive"):
        assert m[cart]["overshoot_pct"] == pytest.approx(expected_os, abs=0.05)
        assert m[cart]["rise_time_s"] == pytest.approx(expected_rise, abs=2 * T)
        assert 0 < m[cart]["rise_time_10_90_s"] < m[cart]["rise_time_s"]
        assert abs(m[cart]["final_error_m"]) < 1e-4


def test_settling_times_and_never() -> None:
    y = np.where(TIME < 1.0, 0.0, np.where(TIME < 2.0, 0.096, 0.0995))
    stalled = np.full_like(TIME, 0.06)
    m = step_metrics(TIME, np.column_stack([y, stalled]), 0.1, np.full_like(TIME, -2.0))
    assert m["active"]["settle_5pct_s"] == pytest.approx(1.0)
    assert m["active"]["settle_3mm_s"] == pytest.approx(2.0)
    assert m["active"]["final_error_m"] == pytest.approx(-0.0005)
    assert m["active"]["rise_time_s"] is None and m["active"]["overshoot_pct"] == 0.0
    assert m["passive"]["settle_3mm_s"] is None and m["passive"]["settle_5pct_s"] is None
    assert m["passive"]["rise_time_s"] is None
    assert m["settled_3mm_s"] is None and m["smc_switches_per_s_settled"] is None
    assert m["max_abs_voltage"] == 2.0


def test_voltage_saturation_and_smc_switching_figures() -> None:
    sat = TIME < 0.5
    smc = np.where(TIME >= 4.0, np.where(np.arange(TIME.size) % 2 == 0, 3.0, -3.0), 0.0)
    y = np.full_like(TIME, 0.1)
    m = step_metrics(TIME, np.column_stack([y, y]), 0.1, np.full_like(TIME, 1.0), sat, smc)
    assert m["saturated_fraction"] == pytest.approx(0.1)
    assert m["smc_switches"] == 999
    assert m["smc_switches_per_s"] == pytest.approx(999 / 5.0)
    assert sign_changes([0.0, 1.0, 0.0, 1.0, -1.0, 0.0, -2.0, 3.0]) == 2
    out = result_json(m, None)
    assert out["file"] is None and set(out["metrics"]) == {"active", "passive"}
    assert out["max_abs_voltage"] == 1.0 and out["smc_switches_per_s"] == m["smc_switches_per_s"]


def test_rejects_mismatched_shapes() -> None:
    with pytest.raises(ValueError, match="position"):
        step_metrics(TIME, np.zeros((10, 2)), 0.1, np.zeros_like(TIME))
