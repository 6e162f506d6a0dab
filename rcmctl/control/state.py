"""Per-tick control state on xi = [q; lambda]: kinematics computed once, read by every task.

Like pink's / mink's `Configuration`: the state owns the (validated, copied) inputs and
one `KinematicState` (FK + Jacobians); tasks, limits and solvers only read from it, so a
tick costs one forward-kinematics pass whatever the number of tasks.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rcmctl import _validate
from rcmctl.kinematics.rcm import KinematicState, RcmKinematics

Vec = NDArray[np.float64]


class ControlState:
    """xi = [q; lambda] with its kinematics.

    Attributes:
        kin: the `RcmKinematics` (robot + scope).
        q: (nq,) configuration (a copy of the input).
        lam: virtual insertion coordinate lambda (0 at the shaft base, 1 at the optics).
        kinematics: `KinematicState` at q (p_ee, p_cam, R_cam_world, J_p_ee, J_p_cam, ...).
        nv: tangent dimension of q; xi_dot has nv + 1 entries.
    """

    def __init__(self, kin: RcmKinematics, q: ArrayLike, lam: float):
        self.kin = kin
        self.kinematics: KinematicState = kin.state(q)  # validates and copies q
        self.q: Vec = self.kinematics.q
        self.lam = _validate.scalar("lam", lam)
        self.nv = kin.nv
        self._J_rcm: Vec | None = None
        self._p_rcm: Vec | None = None

    @property
    def n(self) -> int:
        """Number of velocity variables, nv + 1."""
        return self.nv + 1

    @property
    def p_rcm(self) -> Vec:
        """p_rcm = p_ee + lambda (p_cam - p_ee) (3,) [m], cached for the tick."""
        if self._p_rcm is None:
            self._p_rcm = self.kinematics.p_rcm(self.lam)
        return self._p_rcm

    @property
    def J_rcm(self) -> Vec:
        """J_rcm (3, nv + 1), cached for the tick."""
        if self._J_rcm is None:
            self._J_rcm = self.kinematics.jacobian(self.lam)
        return self._J_rcm
