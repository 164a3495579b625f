"""Cart positions and velocities from encoder counts: what a real rig gives the controller.

Two estimators share one kernel (:func:`rig.control.kernels.estimator_update`):

* :class:`FilteredDerivativeEstimator`: the Quanser-style filtered derivative
  ``A s / (s + A)`` with ``A = 50 rad/s``, discretised by Tustin (the default);
* :class:`KalmanEstimator`: a steady-state Kalman filter on the ZOH model, with
  the friction treated as an unknown force on each cart.

Both: ``reset(counts)`` starts at rest at the measured positions;
``update(counts, voltage_prev=0.0) -> ndarray (4,)`` gives ``[x_ac, x_pc, v_ac, v_pc]``
(m, m/s). ``voltage_prev`` is the voltage applied over the last period (only the
Kalman filter uses it).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from rig.control import kernels as ck
from rig.errors import RigInputError
from rig.model import physical_model
from rig.params import ENCODER_M_PER_COUNT, PlantParams

Array = NDArray[np.float64]

#: Bandwidth A of the filtered derivative A s / (s + A), rad/s (Quanser's usual choice).
DERIVATIVE_BANDWIDTH_RAD_S: float = 50.0


def _check_period(period_s: float, m_per_count: float) -> None:
    if not (math.isfinite(period_s) and period_s > 0):
        raise RigInputError(f"estimator period_s must be > 0, got {period_s}")
    if not (math.isfinite(m_per_count) and m_per_count > 0):
        raise RigInputError(f"estimator m_per_count must be > 0, got {m_per_count}")


class _KernelEstimator:
    """Common state handling; subclasses fill ``kind``, ``est_par`` and ``est_mat``."""

    kind: int
    est_par: Array
    est_mat: Array

    def __init__(self, period_s: float, m_per_count: float) -> None:
        _check_period(period_s, m_per_count)
        self.period_s = float(period_s)
        self.m_per_count = float(m_per_count)
        self.est_state = np.zeros(ck.ES_SIZE)
        self._x = np.zeros(4)

    def reset(self, counts: tuple[int, int] | None = None) -> None:
        """Start again at rest at the positions of ``counts`` (None: at the next update's counts)."""
        self.est_state[:] = 0.0
        if counts is not None:
            ck.estimator_reset(self.kind, self.est_state, float(counts[0]), float(counts[1]), self.m_per_count)

    def update(self, counts: tuple[int, int], voltage_prev: float = 0.0) -> Array:
        """The state estimate (4,) after reading ``counts``; ``voltage_prev`` (V) was applied since the last read."""
        ck.estimator_update(
            self.kind,
            self.est_state,
            self.est_par,
            self.est_mat,
            float(counts[0]),
            float(counts[1]),
            float(voltage_prev),
            self._x,
        )
        return self._x.copy()


class FilteredDerivativeEstimator(_KernelEstimator):
    """Positions from counts; velocities by ``A s / (s + A)`` (Tustin), ``A`` in rad/s (default 50)."""

    kind = ck.EST_DERIVATIVE

    def __init__(
        self,
        period_s: float,
        m_per_count: float = ENCODER_M_PER_COUNT,
        bandwidth_rad_s: float = DERIVATIVE_BANDWIDTH_RAD_S,
    ) -> None:
        super().__init__(period_s, m_per_count)
        if not (math.isfinite(bandwidth_rad_s) and bandwidth_rad_s > 0):
            raise RigInputError(f"derivative bandwidth must be > 0 rad/s, got {bandwidth_rad_s}")
        A, T = bandwidth_rad_s, self.period_s
        self.bandwidth_rad_s = float(bandwidth_rad_s)
        self.est_par = np.array([(2 - A * T) / (2 + A * T), 2 * A / (2 + A * T), self.m_per_count])
        self.est_mat = np.zeros((4, 7))

    def to_dict(self) -> dict[str, object]:
        """Settings for the run file."""
        return {"kind": "derivative", "bandwidth_rad_s": self.bandwidth_rad_s, "discretisation": "tustin"}


def kalman_gain(
    plant: PlantParams, period_s: float, measurement_std_m: float, force_std_n: tuple[float, float]
) -> tuple[Array, Array, Array]:
    """``(Ad, Bd, L)`` of the steady-state Kalman filter (predict-then-correct form) on the ZOH model.

    Process noise: a force on each cart held over a period with standard
    deviations ``force_std_n`` (N), standing for the unmodelled friction.
    Measurement noise: ``measurement_std_m`` (m) on both positions.
    """
    model = physical_model(plant)
    n = 4
    G = np.zeros((n, 3))
    G[:, 0] = model.B[:, 0]
    G[2, 1] = 1.0 / plant.m_ac
    G[3, 2] = 1.0 / plant.m_pc
    M = np.zeros((n + 3, n + 3))
    M[:n, :n] = model.A
    M[:n, n:] = G
    E = scipy.linalg.expm(M * period_s)
    Ad, Gd = E[:n, :n], E[:n, n:]
    Bd, Fd = Gd[:, 0], Gd[:, 1:]
    Qd = Fd @ np.diag(np.square(force_std_n)) @ Fd.T + 1e-14 * np.eye(n)
    C = model.C
    R = measurement_std_m**2 * np.eye(2)
    P = scipy.linalg.solve_discrete_are(Ad.T, C.T, Qd, R)
    L = P @ C.T @ np.linalg.inv(C @ P @ C.T + R)
    return Ad, Bd, L


class KalmanEstimator(_KernelEstimator):
    """Steady-state Kalman filter on the nominal ZOH model (positions measured, velocities estimated)."""

    kind = ck.EST_KALMAN

    def __init__(
        self,
        period_s: float,
        plant: PlantParams,
        m_per_count: float = ENCODER_M_PER_COUNT,
        noise_std_m: float = 0.0,
        force_std_n: tuple[float, float] = (2.0, 0.6),
    ) -> None:
        super().__init__(period_s, m_per_count)
        meas_std = math.sqrt(m_per_count**2 / 12.0 + noise_std_m**2)
        Ad, Bd, L = kalman_gain(plant, self.period_s, meas_std, force_std_n)
        self.force_std_n = force_std_n
        self.est_par = np.array([0.0, 0.0, self.m_per_count])
        self.est_mat = np.ascontiguousarray(np.hstack([Ad, Bd[:, None], L]))

    def to_dict(self) -> dict[str, object]:
        """Settings for the run file."""
        return {"kind": "kalman", "force_std_n": list(self.force_std_n), "gain": self.est_mat[:, 5:].tolist()}


Estimator = FilteredDerivativeEstimator | KalmanEstimator
