"""The one implementation of the estimators and the control law: numba kernels on flat arrays.

Used per tick by :class:`rig.control.stack.ControlStack` (the runtime loop, at
1 kHz) and inside the fast closed-loop runner :mod:`rig.sim.runner`, so the
simulator and the rig run exactly the same arithmetic.

Estimators (``EST_*`` kinds), from encoder counts only:

* ``EST_DERIVATIVE``: positions = counts * m_per_count; velocities by the
  Quanser-style filtered derivative ``A s / (s + A)`` discretised by Tustin,
  ``v_k = a v_{k-1} + g (p_k - p_{k-1})``, ``a = (2 - A T)/(2 + A T)``, ``g = 2 A/(2 + A T)``.
* ``EST_KALMAN``: steady-state Kalman filter on the ZOH model,
  ``x- = Ad x + Bd u_{k-1}``, ``x = x- + L (y - C x-)``.

Control law (``control_law``), with error ``e = x - x_ref``:

* state feedback ``u_fb = -K e`` (the law is u = -K x, NOTES.md section 1);
* SMC via ALQR, eq. (25) with the boundary layer of eq. (29):
  ``u_smc = -q sat(Omega_k, v)``, where the integral sliding surface of
  eq. (24) in discrete time is
  ``Omega_k = Xi (e_k - e_0) - Xi (Phi_cl - I) sum_{j<k} e_j`` with
  ``Phi_cl = Phi - Gam K`` the exact ZOH closed loop at the control period.
  It reduces to eq. (24) (rectangle rule, ``Phi_cl - I ~ T (A - B K)``) as
  T -> 0, and it is exactly invariant along the nominal linear closed loop,
  so ``Omega`` stays 0 in the ideal plant and the SMC term is 0 there;
* the surface restarts (``e_0 = e_k``, sum = 0) on the first step, when the
  reference changes and when the switching term is switched back on;
* switch-off band (paper section 5): with ``band > 0`` the switching term goes
  off once both cart position errors are within ``band`` and comes back on only
  when one exceeds ``band_exit`` (> band): hysteresis, so it does not toggle;
* the sum ``u_fb + u_smc`` is limited to ``+- u_max``; ``saturated`` says when.
"""

from __future__ import annotations

import numpy as np
from numba import njit

EST_DERIVATIVE = 0
EST_KALMAN = 1

# estimator state: [p_ac, p_pc, v_ac, v_pc, initialised]
ES_SIZE = 5
# derivative estimator params: [a, g, m_per_count]
# kalman estimator matrix (4, 7): [Ad | Bd | L]

# controller params
CP_K = 0  # 4 entries
CP_XI = 4  # 4 entries
CP_XI_PHI = 8  # 4 entries: Xi (Phi_cl - I)
CP_Q = 12
CP_BOUNDARY = 13
CP_U_MAX = 14
CP_SMC_ON = 15
CP_BAND = 16
CP_BAND_EXIT = 17
CP_SIZE = 18

# controller state
CS_E0 = 0  # 4 entries
CS_SUM = 4  # 4 entries
CS_REF = 8  # 4 entries: the reference the surface was started for
CS_ACTIVE = 12
CS_INIT = 13
CS_SIZE = 14

# control output
OUT_VOLTAGE = 0
OUT_VOLTAGE_CMD = 1
OUT_FEEDBACK = 2
OUT_SMC = 3
OUT_SLIDING = 4
OUT_SATURATED = 5
OUT_SMC_ACTIVE = 6
OUT_SIZE = 7


@njit(cache=True)
def estimator_reset(kind, est_state, counts_ac, counts_pc, m_per_count) -> None:
    """Start an estimator at rest at the positions the counts give."""
    est_state[0] = counts_ac * m_per_count
    est_state[1] = counts_pc * m_per_count
    est_state[2] = 0.0
    est_state[3] = 0.0
    est_state[4] = 1.0


@njit(cache=True)
def estimator_update(kind, est_state, est_par, est_mat, counts_ac, counts_pc, u_prev, x_out) -> None:
    """One estimator step from the encoder counts (and, for Kalman, the previous voltage); writes x_out (4,)."""
    m_per_count = est_par[2]
    p_ac = counts_ac * m_per_count
    p_pc = counts_pc * m_per_count
    if est_state[4] < 0.5:
        estimator_reset(kind, est_state, counts_ac, counts_pc, m_per_count)
    elif kind == EST_DERIVATIVE:
        a = est_par[0]
        g = est_par[1]
        est_state[2] = a * est_state[2] + g * (p_ac - est_state[0])
        est_state[3] = a * est_state[3] + g * (p_pc - est_state[1])
        est_state[0] = p_ac
        est_state[1] = p_pc
    else:
        xp0 = est_mat[0, 4] * u_prev
        xp1 = est_mat[1, 4] * u_prev
        xp2 = est_mat[2, 4] * u_prev
        xp3 = est_mat[3, 4] * u_prev
        for c in range(4):
            s = est_state[c]
            xp0 += est_mat[0, c] * s
            xp1 += est_mat[1, c] * s
            xp2 += est_mat[2, c] * s
            xp3 += est_mat[3, c] * s
        r_ac = p_ac - xp0
        r_pc = p_pc - xp1
        est_state[0] = xp0 + est_mat[0, 5] * r_ac + est_mat[0, 6] * r_pc
        est_state[1] = xp1 + est_mat[1, 5] * r_ac + est_mat[1, 6] * r_pc
        est_state[2] = xp2 + est_mat[2, 5] * r_ac + est_mat[2, 6] * r_pc
        est_state[3] = xp3 + est_mat[3, 5] * r_ac + est_mat[3, 6] * r_pc
    for i in range(4):
        x_out[i] = est_state[i]


@njit(cache=True)
def _restart_surface(cs, e) -> None:
    for i in range(4):
        cs[CS_E0 + i] = e[i]
        cs[CS_SUM + i] = 0.0


@njit(cache=True)
def control_law(cs, cp, x_est, ref, out) -> None:
    """One control step (see module docstring); updates the controller state ``cs``, writes ``out``."""
    e = np.empty(4)
    fb = 0.0
    for i in range(4):
        e[i] = x_est[i] - ref[i]
        fb -= cp[CP_K + i] * e[i]
    smc = 0.0
    omega = 0.0
    active = False
    if cp[CP_SMC_ON] > 0.5:
        ref_changed = False
        for i in range(4):
            if ref[i] != cs[CS_REF + i]:
                ref_changed = True
            cs[CS_REF + i] = ref[i]
        if cs[CS_INIT] < 0.5 or ref_changed:
            _restart_surface(cs, e)
            cs[CS_INIT] = 1.0
            cs[CS_ACTIVE] = 1.0
        active = cs[CS_ACTIVE] > 0.5
        band = cp[CP_BAND]
        if band > 0.0:
            if active and abs(e[0]) <= band and abs(e[1]) <= band:
                active = False
            elif not active and (abs(e[0]) > cp[CP_BAND_EXIT] or abs(e[1]) > cp[CP_BAND_EXIT]):
                active = True
                _restart_surface(cs, e)
            cs[CS_ACTIVE] = 1.0 if active else 0.0
        for i in range(4):
            omega += cp[CP_XI + i] * (e[i] - cs[CS_E0 + i]) - cp[CP_XI_PHI + i] * cs[CS_SUM + i]
        for i in range(4):
            cs[CS_SUM + i] += e[i]
        if active:
            s = omega / cp[CP_BOUNDARY]
            if s > 1.0:
                s = 1.0
            elif s < -1.0:
                s = -1.0
            smc = -cp[CP_Q] * s
    u = fb + smc
    u_max = cp[CP_U_MAX]
    saturated = False
    v = u
    if v > u_max:
        v = u_max
        saturated = True
    elif v < -u_max:
        v = -u_max
        saturated = True
    out[OUT_VOLTAGE] = v
    out[OUT_VOLTAGE_CMD] = u
    out[OUT_FEEDBACK] = fb
    out[OUT_SMC] = smc
    out[OUT_SLIDING] = omega
    out[OUT_SATURATED] = 1.0 if saturated else 0.0
    out[OUT_SMC_ACTIVE] = 1.0 if active else 0.0


@njit(cache=True)
def stack_step(kind, est_state, est_par, est_mat, counts_ac, counts_pc, u_prev, cs, cp, ref, x_out, out) -> None:
    """The whole per-tick computation from counts: estimator, then control law (writes ``x_out``, ``out``)."""
    estimator_update(kind, est_state, est_par, est_mat, counts_ac, counts_pc, u_prev, x_out)
    control_law(cs, cp, x_out, ref, out)
