"""A controller object around the control-law kernel (shared by feedback and SMC controllers)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rig.control import kernels as ck
from rig.control.base import ControlOutput
from rig.errors import RigInputError

Array = NDArray[np.float64]


def gain_vector(K: ArrayLike, name: str = "gain") -> Array:
    """``K`` as a float (4,) array, or a :class:`RigInputError` naming the problem."""
    arr = np.asarray(K, dtype=float).reshape(-1)
    if arr.shape != (4,):
        raise RigInputError(f"{name} must have 4 entries [x_ac, x_pc, v_ac, v_pc], got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise RigInputError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def output_from_array(out: Array) -> ControlOutput:
    """The :class:`ControlOutput` of a kernel output row."""
    return ControlOutput(
        voltage=float(out[ck.OUT_VOLTAGE]),
        voltage_cmd=float(out[ck.OUT_VOLTAGE_CMD]),
        feedback=float(out[ck.OUT_FEEDBACK]),
        smc=float(out[ck.OUT_SMC]),
        sliding=float(out[ck.OUT_SLIDING]),
        saturated=bool(out[ck.OUT_SATURATED] > 0.5),
        smc_active=bool(out[ck.OUT_SMC_ACTIVE] > 0.5),
    )


class KernelController:
    """Holds the kernel's parameter and state arrays; ``step`` runs :func:`rig.control.kernels.control_law`."""

    def __init__(self, params: Array) -> None:
        if params.shape != (ck.CP_SIZE,):
            raise ValueError("controller parameter array has the wrong size")
        self.params = params
        self.state = np.zeros(ck.CS_SIZE)
        self._out = np.zeros(ck.OUT_SIZE)

    def reset(self, x0: Array | None = None, reference: Array | None = None) -> None:
        """Forget the surface and the band state; the next step starts the surface afresh."""
        self.state[:] = 0.0

    def step_array(self, x_est: Array, reference: Array) -> Array:
        """One step; the kernel output row (indices ``rig.control.kernels.OUT_*``), a view reused per call."""
        ck.control_law(self.state, self.params, x_est, reference, self._out)
        return self._out

    def step(self, x_est: Array, reference: Array) -> ControlOutput:
        """One step: the command for state estimate ``x_est`` (4,) and reference state ``reference`` (4,)."""
        return output_from_array(self.step_array(np.asarray(x_est, dtype=float), np.asarray(reference, dtype=float)))
