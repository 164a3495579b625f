"""The paper's claims (section 4) checked on the friction model: the stall, its removal, the switch-off band.

Friction on (1.0 N active, 0.3 N passive), 10 cm step, 8 s at 1 kHz, LMI gain,
Xi matched by the stall-factor rule at the nominal K_s = 142 N/m.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from rig.control.stack import ControllerSpec, build_stack
from rig.control.xi import predicted_stall_m
from rig.model import physical_model
from rig.params import Config
from rig.sim.plant import SimSettings
from rig.sim.runner import SimResult, simulate

CONFIG = Config()
REFERENCE = 0.1
DURATION = 8.0
SETTINGS = SimSettings()


def run(ks: float, **spec: object) -> SimResult:
    stack = build_stack(ControllerSpec(**spec), CONFIG)  # type: ignore[arg-type]
    return simulate(stack, replace(CONFIG.plant, K_s=ks), SETTINGS, REFERENCE, DURATION, seed=0)


@pytest.mark.parametrize("ks", [135.0, 142.0, 450.0])
def test_linear_feedback_alone_stalls_more_than_5_percent_short(ks: float) -> None:
    result = run(ks, gain="lmi", smc=False)
    final = result.final_state[:2]
    assert np.all(final < REFERENCE * 0.95), final
    assert np.max(np.abs(result.voltage)) <= 6.0


@pytest.mark.parametrize("ks", [135.0, 142.0, 450.0])
def test_smc_with_matched_xi_brings_both_carts_inside_3_mm_and_keeps_them_there(ks: float) -> None:
    result = run(ks, gain="lmi", smc=True, xi="matched")
    m = result.metrics(REFERENCE)
    for cart in ("active", "passive"):
        assert m[cart]["settle_3mm_s"] is not None and m[cart]["settle_3mm_s"] < 4.0
        assert abs(m[cart]["final_error_m"]) < 3e-3
    settled = int(m["settled_3mm_s"] / 1e-3)
    assert np.max(np.abs(result.position[settled:] - REFERENCE)) <= 3e-3
    assert m["max_abs_voltage"] <= 6.0
    assert np.max(np.abs(result.voltage_out)) <= 6.0


@pytest.mark.parametrize("ks", [135.0, 142.0, 450.0])
def test_table_2_xi_with_the_lmi_gain_leaves_the_stall_the_rule_predicts(ks: float) -> None:
    stack = build_stack(ControllerSpec(gain="lmi", smc=True, xi="paper"), CONFIG)
    assert stack.warnings  # the stall factor is above 1
    predicted = predicted_stall_m(stack.Xi, stack.K, physical_model(CONFIG.plant), SETTINGS.breakaway_passive, ks)
    result = simulate(stack, replace(CONFIG.plant, K_s=ks), SETTINGS, REFERENCE, DURATION, seed=0)
    simulated = abs(float(np.mean(result.final_state[:2])) - REFERENCE)  # common-mode error
    # side by side: predicted (upper bound, deflection at the edge of the band) vs simulated
    print(f"K_s {ks:g}: predicted stall {predicted * 1e3:.1f} mm, simulated {simulated * 1e3:.1f} mm")
    assert 0.8 * predicted <= simulated <= 1.05 * predicted
    matched = run(ks, gain="lmi", smc=True, xi="matched")
    assert abs(float(np.mean(matched.final_state[:2])) - REFERENCE) < 0.1 * predicted


def test_the_switch_off_band_cuts_switching_after_settling_tenfold_and_stays_inside_3_mm() -> None:
    plain = run(142.0, gain="lmi", smc=True).metrics(REFERENCE)
    banded_result = run(142.0, gain="lmi", smc=True, smc_band_m=2.5e-3)
    banded = banded_result.metrics(REFERENCE)
    before = plain["smc_switches_per_s_settled"]
    after = banded["smc_switches_per_s_settled"]
    print(f"SMC sign changes after settling: {before:.1f} /s without the band, {after:.1f} /s with +-2.5 mm")
    assert before > 0 and after * 10 <= before
    settled = int(banded["settled_3mm_s"] / 1e-3)
    assert np.max(np.abs(banded_result.position[settled:] - REFERENCE)) <= 3e-3
    # hysteresis: it switched off once and never toggled back
    assert np.count_nonzero(np.diff(banded_result.smc_active.astype(int))) == 1


def test_runs_are_deterministic_under_a_seed_with_noise() -> None:
    noisy = replace(SETTINGS, noise_std_m=30e-6)
    stack = build_stack(ControllerSpec(gain="lmi", smc=True), CONFIG)
    a = simulate(stack, CONFIG.plant, noisy, REFERENCE, 2.0, seed=4)
    b = simulate(stack, CONFIG.plant, noisy, REFERENCE, 2.0, seed=4)
    c = simulate(stack, CONFIG.plant, noisy, REFERENCE, 2.0, seed=5)
    assert np.array_equal(a.position, b.position) and np.array_equal(a.counts, b.counts)
    assert not np.array_equal(a.counts, c.counts)
