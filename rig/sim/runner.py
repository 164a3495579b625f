"""Closed-loop runs on the simulated plant as fast as possible (not in real time).

:func:`simulate` runs a :class:`rig.control.stack.ControlStack` against the
plant in one numba loop (:func:`run_kernel`) that calls the very same kernels as
:class:`rig.sim.plant.Plant` (physics) and :meth:`ControlStack.step` (estimator
and control law). At each tick ``t_k = k T`` the encoders are read, the command
is computed and then held over ``[t_k, t_k+1)`` while the plant advances by
whole sub-steps. With ``ideal=True`` the controller gets the true state instead
of the counts (for checks against linear theory).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

from rig.control import kernels as ck
from rig.control.stack import ControlStack
from rig.params import PlantParams
from rig.sim import kernels as sk
from rig.sim.plant import SimSettings, discretised, initial_arrays, kernel_params

Array = NDArray[np.float64]

# columns of the per-tick record
R_STATE = 0  # 4: true state at t_k
R_COUNTS = 4  # 2: encoder counts read at t_k
R_EST = 6  # 4: the controller's state estimate
R_REF = 10  # reference of both carts, m
R_OUT = 11  # OUT_SIZE: the control output (kernel order)
R_V_APPLIED = R_OUT + ck.OUT_SIZE  # voltage at the motor terminals over [t_k, t_k+1), V (last sub-step)
R_SIZE = R_V_APPLIED + 1


@njit(cache=True)
def run_kernel(x, aux, vbuf, phi, gam, par, n_sub, m_per_count, noise, ideal,
               kind, est_state, est_par, est_mat, cs, cp, refs, rec) -> None:  # fmt: skip
    """The closed loop over ``len(refs)`` ticks; fills ``rec`` (n_ticks, R_SIZE)."""
    x_est = np.zeros(4)
    out = np.zeros(ck.OUT_SIZE)
    ref = np.zeros(4)
    work = np.zeros(x.shape[0])
    u_prev = 0.0
    for k in range(refs.shape[0]):
        c_ac = sk.encoder_counts(x[0], noise[k, 0], m_per_count)
        c_pc = sk.encoder_counts(x[1], noise[k, 1], m_per_count)
        ref[0] = refs[k]
        ref[1] = refs[k]
        for i in range(4):
            rec[k, R_STATE + i] = x[i]
        if ideal:
            for i in range(4):
                x_est[i] = x[i]
            ck.control_law(cs, cp, x_est, ref, out)
        else:
            ck.stack_step(kind, est_state, est_par, est_mat, float(c_ac), float(c_pc), u_prev, cs, cp, ref, x_est, out)
        u_prev = out[ck.OUT_VOLTAGE]
        sk.plant_advance(x, aux, vbuf, phi, gam, par, u_prev, n_sub, work)
        rec[k, R_COUNTS] = c_ac
        rec[k, R_COUNTS + 1] = c_pc
        for i in range(4):
            rec[k, R_EST + i] = x_est[i]
        rec[k, R_REF] = refs[k]
        for i in range(ck.OUT_SIZE):
            rec[k, R_OUT + i] = out[i]
        rec[k, R_V_APPLIED] = aux[sk.AUX_V_APPLIED]


@dataclass
class SimResult:
    """One simulated run, per tick (N ticks at the control period). SI units.

    ``state`` is the plant's true state at each tick; ``state_est`` what the
    controller estimated from the counts; ``voltage`` the voltage at the motor
    terminals; ``voltage_out`` the controller's output after its limit.
    """

    time_s: Array
    state: Array
    counts: NDArray[np.int64]
    state_est: Array
    reference: Array
    voltage: Array
    voltage_cmd: Array
    voltage_out: Array
    feedback: Array
    smc: Array
    sliding: Array
    saturated: NDArray[np.bool_]
    smc_active: NDArray[np.bool_]
    final_state: Array
    m_per_count: float

    @property
    def position(self) -> Array:
        """True cart positions (N, 2), m."""
        return self.state[:, :2]

    @property
    def measured_position(self) -> Array:
        """Positions from the encoder counts (N, 2), m (what a real rig records)."""
        return self.counts * self.m_per_count

    def datasets(self) -> dict[str, Array]:
        """The per-tick datasets of the run file, named as in the runtime's schema (docs/simulator.md).

        ``position`` and ``state`` follow the runtime: measured positions and the
        controller's estimate; the simulator adds the truth (``true_position``,
        ``true_state``) and ``voltage_motor``, the voltage at the motor terminals.
        """
        return {
            "time": self.time_s,
            "counts": self.counts,
            "position": self.measured_position,
            "state": self.state_est,
            "reference": np.column_stack([self.reference, self.reference]),
            "voltage": self.voltage_out,
            "voltage_cmd": self.voltage_cmd,
            "feedback": self.feedback,
            "smc": self.smc,
            "sliding": self.sliding,
            "saturated": self.saturated.astype(np.uint8),
            "smc_active": self.smc_active.astype(np.uint8),
            "true_position": self.position,
            "true_state": self.state,
            "voltage_motor": self.voltage,
        }

    def metrics(self, reference_m: float | None = None) -> dict[str, Any]:
        """:func:`rig.metrics.step_metrics` of this run (the reference defaults to the last one)."""
        from rig.metrics import step_metrics

        ref = float(self.reference[-1]) if reference_m is None else reference_m
        return step_metrics(self.time_s, self.position, ref, self.voltage, self.saturated, self.smc)


def substeps_per_period(settings: SimSettings, period_s: float) -> tuple[int, float]:
    """``(n_sub, h)``: whole sub-steps per control period and their length (<= settings.step_s), s."""
    n_sub = max(1, math.ceil(period_s / settings.step_s - 1e-9))
    return n_sub, period_s / n_sub


def reference_samples(reference: float | Callable[[float], float] | Array, time_s: Array) -> Array:
    """The reference (m) at each tick: a constant, a function of time, or an array per tick."""
    if callable(reference):
        return np.array([float(reference(float(t))) for t in time_s])
    arr = np.asarray(reference, dtype=float)
    if arr.ndim == 0:
        return np.full(time_s.shape, float(arr))
    if arr.shape != time_s.shape:
        raise ValueError("reference array must have one value per tick")
    return arr.copy()


def simulate(
    stack: ControlStack,
    plant: PlantParams,
    settings: SimSettings,
    reference: float | Callable[[float], float] | Array,
    duration_s: float,
    seed: int | None = 0,
    ideal: bool = False,
    x0: Array | None = None,
) -> SimResult:
    """Run ``stack`` against the plant for ``duration_s`` s at the stack's rate; deterministic under ``seed``."""
    T = stack.period_s
    n_ticks = round(duration_s / T)
    time_s = np.arange(n_ticks) * T
    refs = reference_samples(reference, time_s)
    n_sub, h = substeps_per_period(settings, T)
    phi, gam = discretised(plant, settings, h)
    par = kernel_params(settings)
    x, aux, vbuf = initial_arrays(phi.shape[0], settings, x0)
    rng = np.random.default_rng(seed)
    if settings.noise_std_m > 0 and not ideal:
        noise = rng.normal(0.0, settings.noise_std_m, (n_ticks, 2))
    else:
        noise = np.zeros((n_ticks, 2))
    stack.reset()
    est, ctl = stack.estimator, stack.controller
    rec = np.zeros((n_ticks, R_SIZE))
    run_kernel(
        x, aux, vbuf, phi, gam, par, n_sub, settings.encoder_m_per_count, noise, bool(ideal),
        est.kind, est.est_state, est.est_par, est.est_mat, ctl.state, ctl.params, refs, rec,
    )  # fmt: skip
    o = R_OUT
    return SimResult(
        time_s=time_s,
        state=rec[:, R_STATE : R_STATE + 4].copy(),
        counts=rec[:, R_COUNTS : R_COUNTS + 2].astype(np.int64),
        state_est=rec[:, R_EST : R_EST + 4].copy(),
        reference=rec[:, R_REF].copy(),
        voltage=rec[:, R_V_APPLIED].copy(),
        voltage_cmd=rec[:, o + ck.OUT_VOLTAGE_CMD].copy(),
        voltage_out=rec[:, o + ck.OUT_VOLTAGE].copy(),
        feedback=rec[:, o + ck.OUT_FEEDBACK].copy(),
        smc=rec[:, o + ck.OUT_SMC].copy(),
        sliding=rec[:, o + ck.OUT_SLIDING].copy(),
        saturated=rec[:, o + ck.OUT_SATURATED] > 0.5,
        smc_active=rec[:, o + ck.OUT_SMC_ACTIVE] > 0.5,
        final_state=x[:4].copy(),
        m_per_count=stack.spec.m_per_count,
    )
