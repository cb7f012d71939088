"""The constant generalized disturbance d of the stage torque, u = ID(q, v, a, f) - d, for every solver.

A generalized force d (nv,) that acts on the robot besides its motors (a model error, an
unmodelled load) changes the inverse-dynamics model (19) into

    ID(q, v, a, f) = u + d,   that is   u = ID(q, v, a, f) - d,

and the forward dynamics into a = FD(q, v, u + d, f). d is a parameter, constant over the
horizon and during an update: no derivative of the stage functions changes (∂u/∂z = ∂ID/∂z),
only their values. :class:`StageDisturbance` holds d and applies it; the stage model of the
Newton solver (:class:`.model.StageModel`) and the inverse-dynamics formulation of C/GMRES
each hold one, so both solvers see the same equation.
"""

from __future__ import annotations

import math

import numpy as np

from ..robot import Robot


class StageDisturbance:
    """d of u = ID - d, or None (no disturbance: the methods return their argument).

    ``rows``: the number of stages whose torques (rows, nv) :meth:`apply` takes at once; d is kept copied
    into each of these rows, so that u = ID - d of a horizon is one elementwise pass (numpy's broadcast
    of a vector over rows costs several times more for the few joints of a stage).
    """

    def __init__(self, robot: Robot, rows: int = 0):
        self.robot = robot
        self.value: np.ndarray | None = None
        self._buffer = np.zeros(robot.nv)  # d, copied in at each set (a closed loop sets it at every update)
        self._rows = np.zeros((rows, robot.nv))  # d in every row, as of the last set, bind or refresh
        self._zero = np.zeros(robot.nv)

    def set(self, d) -> None:
        """Set d (nv,) (copied), None for none; raises ``ValueError`` naming the problem when d is not a finite
        (nv,) vector."""
        if d is None:
            self.value = None
            return
        b = self._buffer
        # a float (nv,) array whose squared norm is finite is finite: copied without the full check
        if type(d) is np.ndarray and d.shape == b.shape and d.dtype == b.dtype and math.isfinite(d @ d):
            np.copyto(b, d)
        else:
            np.copyto(b, self.robot.check_generalized_force(d, "disturbance"))
        self.value = b
        self.refresh()

    def bind(self, d: np.ndarray) -> None:
        """Read d from the array ``d`` (nv,), as its owner updates it in place (an observer's estimate, finite
        by construction), at each :meth:`refresh` (the stage model's linearization: d is constant during one
        solver iteration): no copy and no check per update. ``set`` and ``set(None)`` end the binding.
        Raises ``ValueError`` unless ``d`` is a float64 (nv,) array."""
        if not (isinstance(d, np.ndarray) and d.dtype == np.float64 and d.shape == self._buffer.shape):
            raise ValueError(f"disturbance: bind takes a float64 array of shape ({self.robot.nv},), got "
                             f"{type(d).__name__} {getattr(d, 'dtype', '')} {getattr(d, 'shape', '')}")
        self.robot.check_generalized_force(d, "disturbance")
        self.value = d
        self.refresh()

    def refresh(self) -> None:
        """Copy d into the rows of :meth:`apply` (for a bound d: its current value)."""
        if self.value is not None and self._rows.shape[0]:
            np.copyto(self._rows, self.value)

    def rows(self) -> np.ndarray | None:
        """d in each of the rows (rows, nv) as of the last refresh, None without a disturbance."""
        return None if self.value is None else self._rows

    def kernel_operands(self) -> tuple[np.ndarray, np.ndarray]:
        """(d (nv,), the rows (rows, nv)) for a compiled pass that writes ID - d and refreshes the rows
        (:func:`.kernels.pack_free_stages`); d is zero without a disturbance."""
        return (self._zero if self.value is None else self.value), self._rows

    def torque(self, id_torque: np.ndarray) -> np.ndarray:
        """u = ID - d from ID (..., nv) (ID itself, not a copy, without a disturbance)."""
        return id_torque if self.value is None else id_torque - self.value

    def apply(self, id_torque: np.ndarray) -> np.ndarray:
        """u = ID - d written over ID (..., nv), the caller's array (ID itself without a disturbance); ID of
        ``rows`` stages takes d as of the last refresh."""
        if self.value is None:
            return id_torque
        return np.subtract(id_torque, self._rows if id_torque.shape == self._rows.shape else self.value,
                           out=id_torque)

    def acting_force(self, tau: np.ndarray) -> np.ndarray:
        """tau + d: the generalized force on the robot when its motors apply tau (for FD(q, v, tau + d))."""
        return tau if self.value is None else tau + self.value
