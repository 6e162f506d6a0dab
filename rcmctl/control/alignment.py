"""Target-oriented rotation alignment (paper Sec. IV-B), CasADi + IPOPT, at camera rate.

The target pixel r_pix is back-projected with a depth (the target's metric depth when
known, else a working distance) to a world point r_w. With lambda fixed, the scope may
only rotate about the RCM point p_w; an incremental rotation R_delta = exp([omega]x)
moves the optical axis a_w and the optical centre O_w to

    a' = R_delta a_w,    b' = (r_w - p_w - R_delta (O_w - p_w)) / ||...||,

and omega solves

    min_omega ||a' x b'||^2 + eta max(0, -a'^T b') + rho ||omega||^2,

the paper's objective plus a tiny rho that picks the smallest such rotation (roll about
the optical axis does not change the objective). R_des = R_delta* R_cur.

The exponential map is written with the series of A = sin(t)/t and B = (1 - cos t)/t^2
below t^2 = 1e-4 and the closed form (on a clamped t^2) above, so its gradient is finite
everywhere, including omega = 0 where norm(omega) would give NaN.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from rcmctl import _validate
from rcmctl.errors import InvalidValue
from rcmctl.kinematics.camera import Intrinsics, backproject

Vec = NDArray[np.float64]
_SERIES_BELOW = 1e-4  # [rad^2] t^2 below which the series of A and B is used


def exp_so3(omega: ca.SX) -> ca.SX:
    """Rodrigues' formula R = I + A [w]x + B [w]x^2 with a finite gradient at w = 0."""
    t2 = ca.dot(omega, omega)
    t2c = ca.fmax(t2, _SERIES_BELOW)  # the closed form only ever sees t^2 >= 1e-4
    tc = ca.sqrt(t2c)
    A = ca.if_else(t2 < _SERIES_BELOW, 1 - t2 / 6 + t2**2 / 120, ca.sin(tc) / tc)
    B = ca.if_else(t2 < _SERIES_BELOW, 0.5 - t2 / 24 + t2**2 / 720, (1 - ca.cos(tc)) / t2c)
    K = ca.skew(omega)
    return ca.SX.eye(3) + A * K + B * (K @ K)


FAR = 1e9  # [m] the NLP's farthest target point from the RCM point (see `_within_reach`)


def _within_reach(r_w: Vec, p_w: Vec) -> Vec:
    """r_w, or for a point farther than `FAR` from p_w (max-abs component: no squares,
    which overflow beyond about 1e154 m and made b' = 0, a false "aligned") the point at
    that distance along the same direction. The NLP only sees the direction of
    b = (r_w - p_w) - R (O_w - p_w); this moves it by at most |O_w - p_w| / FAR rad
    (1e-9 rad for a 1 m scope)."""
    d = r_w - p_w
    m = float(np.max(np.abs(d)))
    if m <= FAR:
        return r_w
    return p_w + d * (FAR / m)


@dataclass(frozen=True)
class AlignmentResult:
    """Outcome of one alignment solve."""

    R_des: Vec  # (3, 3) desired camera orientation in world
    omega: Vec  # (3,) optimal incremental rotation [rad], world frame
    r_world: Vec  # (3,) back-projected target [m]
    objective: float  # ||a' x b'||^2 + eta max(0, -a'^T b') + rho ||omega||^2 at omega*
    misalignment: float  # [rad] angle between a' and b' at omega*
    success: bool
    status: str  # IPOPT return status
    iterations: int
    solve_time: float  # [s]


class RotationAligner:
    """The alignment NLP, built once; `align(...)` solves it warm-started.

    Args:
        intrinsics: camera intrinsics (pixels -> rays).
        eta: weight of the "target behind the camera" penalty (paper's eta).
        regularization: rho, weight of ||omega||^2 (selects the smallest rotation).
        working_distance: [m] depth used when a target has no metric depth.
        tol, max_iter: IPOPT settings.
    """

    def __init__(
        self,
        intrinsics: Intrinsics,
        eta: float = 1.0,
        regularization: float = 1e-6,
        working_distance: float = 0.08,
        tol: float = 1e-12,
        max_iter: int = 100,
    ):
        if not isinstance(intrinsics, Intrinsics):
            raise InvalidValue(f"intrinsics must be an Intrinsics, got {type(intrinsics).__name__}")
        for name, value in (("eta", eta), ("regularization", regularization)):
            if not (np.isfinite(value) and value >= 0):
                raise InvalidValue(f"{name} must be >= 0, got {value}")
        if not (np.isfinite(working_distance) and working_distance > 0):
            raise InvalidValue(f"working_distance must be > 0 [m], got {working_distance}")
        self.intrinsics = intrinsics
        self.eta = float(eta)
        self.regularization = float(regularization)
        self.working_distance = float(working_distance)
        w = ca.SX.sym("omega", 3)
        par = ca.SX.sym("p", 12)  # a_w, r_w, p_w, O_w
        a_w, r_w, p_w, O_w = par[0:3], par[3:6], par[6:9], par[9:12]
        R = exp_so3(w)
        a1 = R @ a_w
        b = r_w - p_w - R @ (O_w - p_w)
        b1 = b / ca.sqrt(ca.dot(b, b) + 1e-18)
        c = ca.cross(a1, b1)
        f = (
            ca.dot(c, c)
            + self.eta * ca.fmax(0, -ca.dot(a1, b1))
            + self.regularization * ca.dot(w, w)
        )
        self.objective = ca.Function("alignment_objective", [w, par], [f])
        self.gradient = ca.Function("alignment_gradient", [w, par], [ca.gradient(f, w)])
        self._misalignment = ca.Function(
            "misalignment", [w, par], [ca.atan2(ca.norm_2(c), ca.dot(a1, b1))]
        )
        opts = {
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "print_time": False,
            "ipopt.tol": float(tol),
            "ipopt.max_iter": int(max_iter),
        }
        self._solver = ca.nlpsol("alignment", "ipopt", {"x": w, "p": par, "f": f}, opts)
        self._R_des_prev: Vec | None = None

    def reset(self) -> None:
        """Forget the warm start."""
        self._R_des_prev = None

    def target_point(self, pixel: ArrayLike, depth: float | None, T_cam_world: pin.SE3) -> Vec:
        """r_w: the pixel back-projected with `depth` [m] (None: the working distance)."""
        z = self.working_distance if depth is None else _validate.scalar("depth", depth)
        return backproject(pixel, z, T_cam_world, self.intrinsics)

    def align(
        self,
        pixel: ArrayLike,
        depth: float | None,
        T_cam_world: pin.SE3,
        p_rcm: ArrayLike,
    ) -> AlignmentResult:
        """Solve for omega*; returns R_des = exp(omega*) R_cur.

        Warm start: the previous R_des transported to the current orientation,
        omega_0 = log(R_des_prev R_cur^T) (the previous omega* if the camera has not moved).
        """
        p_w = _validate.vector("p_rcm", p_rcm, 3)
        r_w = self.target_point(pixel, depth, T_cam_world)
        R_cur = T_cam_world.rotation
        O_w = T_cam_world.translation
        a_w = R_cur[:, 2]
        par = np.concatenate([a_w, _within_reach(r_w, p_w), p_w, O_w])
        w0 = np.zeros(3)
        if self._R_des_prev is not None:
            w0 = np.asarray(pin.log3(self._R_des_prev @ R_cur.T))
        t0 = time.perf_counter()
        sol = self._solver(x0=w0, p=par)
        elapsed = time.perf_counter() - t0
        stats = self._solver.stats()
        omega = np.asarray(sol["x"], dtype=float).reshape(3)
        success = bool(stats.get("success", False)) and bool(np.all(np.isfinite(omega)))
        if not np.all(np.isfinite(omega)):
            omega = np.zeros(3)
        R_des = np.asarray(pin.exp3(omega)) @ R_cur
        if success:
            self._R_des_prev = R_des
        return AlignmentResult(
            R_des=R_des,
            omega=omega,
            r_world=r_w,
            objective=float(self.objective(omega, par)),
            misalignment=float(self._misalignment(omega, par)),
            success=success,
            status=str(stats.get("return_status", "")),
            iterations=int(stats.get("iter_count", 0)),
            solve_time=elapsed,
        )
