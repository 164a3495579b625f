"""The one implementation of the plant's physics: numba kernels on flat arrays.

Every simulated plant (:class:`rig.sim.plant.Plant`, :class:`rig.sim.batch.BatchPlant`
and the fast closed-loop runner :mod:`rig.sim.runner`) advances through
:func:`plant_substep`; nothing else integrates the carts.

Integration method (see ``docs/simulator.md``): over each fixed sub-step ``h``
the linear part (spring, viscous friction, back-EMF, motor electrics) is
integrated *exactly* by its zero-order-hold matrix exponential
``x+ = Phi x + Gam [V, f_ac, f_pc]``, with the voltage and the two friction
forces held over the sub-step. The friction forces are chosen per sub-step by
an implicit (Moreau-type) stick-slip rule, equivalent to Karnopp's model:

* a cart at rest stays exactly at rest (velocity 0, position unchanged) while
  the force needed to hold it over the sub-step is within its breakaway level;
* a moving cart feels ``-F_c sign(v)``; if that force would reverse its velocity
  within the sub-step, it stops at zero instead (then it is at rest).

So a stuck cart never chatters and no zero-velocity window needs tuning.

Arrays (all float64):

* ``x`` (n,): n = 4 ``[x_ac, x_pc, v_ac, v_pc]`` or n = 5 with the motor current ``i`` (A).
* ``aux`` (AUX_SIZE,): per-plant bookkeeping, indices ``AUX_*``.
* ``vbuf`` (>= 1,): the input-delay line of sub-step voltages.
* ``phi`` (n, n), ``gam`` (n, 3): the sub-step discretisation (columns: V, f_ac, f_pc).
* ``par`` (PAR_SIZE,): friction levels, disturbance, limits, indices ``PAR_*``.
* ``work`` (n,): scratch.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# aux indices
AUX_STUCK_AC = 0  #: 1.0 while the active cart is held by stiction
AUX_STUCK_PC = 1  #: 1.0 while the passive cart is held by stiction
AUX_V_APPLIED = 2  #: voltage at the motor terminals during the last sub-step, V
AUX_DELAY_HEAD = 3  #: read/write position in the delay line
AUX_DELAY_LEN = 4  #: delay length in sub-steps (0 = none)
AUX_SIZE = 5

# par indices
PAR_FC_AC = 0  #: Coulomb (sliding) friction of the active cart, N
PAR_FS_AC = 1  #: breakaway (static) friction of the active cart, N
PAR_FC_PC = 2  #: Coulomb friction of the passive cart, N
PAR_FS_PC = 3  #: breakaway friction of the passive cart, N
PAR_DIST_AC = 4  #: disturbance force on the active cart, N
PAR_DIST_PC = 5  #: disturbance force on the passive cart, N
PAR_V_LIMIT = 6  #: amplifier saturation, V (<= 0: none)
PAR_STOP = 7  #: end stops at +- this position, m (<= 0: none)
PAR_SIZE = 8


@njit(cache=True)
def _friction(v_trial: float, g: float, stuck: bool, f_coulomb: float, f_break: float) -> tuple[float, bool]:
    """Friction force over one sub-step and whether the cart ends at rest (implicit stick-slip)."""
    bound = f_break if stuck else f_coulomb
    if bound <= 0.0:
        return 0.0, False
    if abs(v_trial) <= g * bound:
        return -v_trial / g, True
    if v_trial > 0.0:
        return -f_coulomb, False
    return f_coulomb, False


@njit(cache=True)
def plant_substep(x, aux, phi, gam, par, v_motor, work) -> None:
    """Advance one plant by one sub-step with ``v_motor`` (V) at the motor terminals; in place."""
    n = x.shape[0]
    d_ac = par[PAR_DIST_AC]
    d_pc = par[PAR_DIST_PC]
    for r in range(n):
        acc = gam[r, 0] * v_motor + gam[r, 1] * d_ac + gam[r, 2] * d_pc
        for c in range(n):
            acc += phi[r, c] * x[c]
        work[r] = acc
    was_stuck_ac = aux[AUX_STUCK_AC] > 0.5
    was_stuck_pc = aux[AUX_STUCK_PC] > 0.5
    f_ac, stick_ac = _friction(work[2], gam[2, 1], was_stuck_ac, par[PAR_FC_AC], par[PAR_FS_AC])
    f_pc, stick_pc = _friction(work[3], gam[3, 2], was_stuck_pc, par[PAR_FC_PC], par[PAR_FS_PC])
    x0_ac = x[0]
    x0_pc = x[1]
    for r in range(n):
        x[r] = work[r] + gam[r, 1] * f_ac + gam[r, 2] * f_pc
    if stick_ac:
        x[2] = 0.0
        if was_stuck_ac:
            x[0] = x0_ac
    if stick_pc:
        x[3] = 0.0
        if was_stuck_pc:
            x[1] = x0_pc
    aux[AUX_STUCK_AC] = 1.0 if stick_ac else 0.0
    aux[AUX_STUCK_PC] = 1.0 if stick_pc else 0.0
    stop = par[PAR_STOP]
    if stop > 0.0:
        for i in range(2):
            if x[i] > stop:
                x[i] = stop
                if x[2 + i] > 0.0:
                    x[2 + i] = 0.0
            elif x[i] < -stop:
                x[i] = -stop
                if x[2 + i] < 0.0:
                    x[2 + i] = 0.0


@njit(cache=True)
def plant_advance(x, aux, vbuf, phi, gam, par, v_cmd, n_sub, work) -> None:
    """Hold the command ``v_cmd`` (V) for ``n_sub`` sub-steps: saturation, delay line, physics."""
    v = v_cmd
    v_lim = par[PAR_V_LIMIT]
    if v_lim > 0.0:
        if v > v_lim:
            v = v_lim
        elif v < -v_lim:
            v = -v_lim
    n_delay = int(aux[AUX_DELAY_LEN])
    for _ in range(n_sub):
        if n_delay > 0:
            head = int(aux[AUX_DELAY_HEAD])
            v_motor = vbuf[head]
            vbuf[head] = v
            aux[AUX_DELAY_HEAD] = float((head + 1) % n_delay)
        else:
            v_motor = v
        aux[AUX_V_APPLIED] = v_motor
        plant_substep(x, aux, phi, gam, par, v_motor, work)


@njit(cache=True)
def encoder_counts(position_m: float, noise_m: float, m_per_count: float) -> int:
    """What an incremental encoder reads at ``position_m`` (+ noise): the count cell it is in."""
    return int(np.floor((position_m + noise_m) / m_per_count + 1e-9))
