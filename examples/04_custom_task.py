"""04 - A task and a limit of your own in the controller's hierarchy.

The composition protocol (docs/embedding.md): a `Task` gives error(state) and
jacobian(state) on xi = [q; lambda], a `Limit` gives rows G xi_dot <= h with a `kind`
that tells the solvers what they mean. Here a user task keeps a given tool-tip point at
the image centre (the camera frame's pose and Jacobian come from `ControlState`), and a
user limit caps the camera's angular speed (a velocity-kind limit: hqp holds it exactly,
pinv scales to it). Both join the "hold" mode's top level next to the RCM; a user
insertion task there keeps the scope from pulling out to centre the point by zooming out.
While the speed limit binds, that level cannot be met: hqp's weighted least squares then
lets the RCM (rows weighted 100) yield a few micrometres, pinv scales the whole level.

    python examples/04_custom_task.py [--problem panda] [--hierarchy hqp] [--seconds 3]
"""

from __future__ import annotations

import argparse

import numpy as np

from rcmctl import LaparoscopeController, Problem
from rcmctl.control import ControlState, Limit, LimitKind, LimitRows, Task
from rcmctl.control.tasks import InsertionTask
from rcmctl.kinematics.rcm import skew

CAMERA = "scope_camera"  # the scope's camera frame (OpenCV axes: z along the optical axis)


class PointInViewTask(Task):
    """f = (X / Z, Y / Z) of a world point p in the camera frame, target 0:
    e = -f (2,), J = d f / d xi_dot (2, nv + 1), so that the hierarchy's J xi_dot = K e
    moves the point toward the image centre."""

    name = "point_in_view"

    def __init__(self, p_world: np.ndarray, gain: float = 2.0, weight: float = 10.0):
        super().__init__(gain, weight=weight)  # weight: against the held orientation
        self.p_world = np.asarray(p_world, dtype=float)

    def _in_camera(self, state: ControlState):
        T = state.frame_pose(CAMERA)
        return T.rotation.T @ (self.p_world - T.translation), T

    def error(self, state: ControlState) -> np.ndarray:
        p, _ = self._in_camera(state)
        return -p[:2] / p[2]

    def jacobian(self, state: ControlState) -> np.ndarray:
        # p_c = R^T (p - o)  =>  d p_c = R^T ([p - o]x J_omega - J_o) xi_dot
        p, T = self._in_camera(state)
        J = state.frame_jacobian(CAMERA)  # (6, nv + 1): [linear; angular], world axes
        r = self.p_world - T.translation
        dp = T.rotation.T @ (skew(r) @ J[3:] - J[:3])
        X, Y, Z = p
        return np.array([[1 / Z, 0.0, -X / Z**2], [0.0, 1 / Z, -Y / Z**2]]) @ dp


class CameraAngularSpeedLimit(Limit):
    """|omega_i| <= w_max [rad/s] on the camera's world angular velocity: rows
    [J_omega; -J_omega] xi_dot <= w_max (a bound on a velocity: kind velocity)."""

    name = "camera_angular_speed"
    kind = LimitKind.VELOCITY

    def __init__(self, w_max: float):
        self.w_max = w_max
        self.labels = tuple(f"{self.name}:{a}:{s}" for s in ("upper", "lower") for a in "xyz")

    def rows(self, state: ControlState) -> LimitRows:
        J_omega = state.frame_jacobian(CAMERA)[3:]
        return LimitRows(np.vstack([J_omega, -J_omega]), np.full(6, self.w_max), self.labels)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", default="panda")
    ap.add_argument("--hierarchy", default="hqp", choices=["hqp", "pinv"])
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--max-angular-speed", type=float, default=0.2, help="[rad/s]")
    args = ap.parse_args()

    problem = Problem.load(args.problem)
    kin = problem.kinematics()
    q = problem.q0_configuration(kin.robot)
    lam = kin.lambda_at(q, problem.p_trocar).lam
    # the tool tip: 8 cm ahead of the camera, 17 degrees off its optical axis
    T0 = kin.camera_pose(q)
    d = np.array([0.3, -0.2, 1.0])
    tool_tip = T0.translation + 0.08 * T0.rotation @ (d / np.linalg.norm(d))

    view = PointInViewTask(tool_tip)
    keep_depth = InsertionTask(lam, gain=5.0)
    keep_depth.weight = 10.0
    ctrl = LaparoscopeController.from_problem(
        problem,
        hierarchy=args.hierarchy,
        kinematics=kin,
        # (task, level, modes): level 0 of "hold" is [RCM, orientation held, + these]
        extra_tasks=[(view, 0, ("hold",)), (keep_depth, 0, ("hold",))],
        extra_limits=[CameraAngularSpeedLimit(args.max_angular_speed)],
    )
    K = problem.intrinsics()
    offset0 = float(np.linalg.norm(view.error(ControlState(kin, q, lam))))
    rcm, w_max = [], 0.0
    for _ in range(round(args.seconds / ctrl.dt)):  # a kinematic loop: the robot follows
        cmd = ctrl.step(q, lam)
        if cmd.diagnostics.stopped:
            raise SystemExit(f"stopped: {cmd.diagnostics.reason}")
        w_max = max(w_max, float(np.abs(kin.state(q).J_omega @ cmd.qdot).max()))
        rcm.append(cmd.diagnostics.rcm_error)
        q, lam = cmd.q_next, cmd.lam_next
    offset = float(np.linalg.norm(view.error(ControlState(kin, q, lam))))
    px = offset * K.fx
    print(
        f"{args.hierarchy} on {problem.name}: tool tip {offset0 * K.fx:.0f} px -> {px:.1f} px "
        f"from the image centre in {args.seconds:g} s; camera angular speed max "
        f"{w_max:.4f} rad/s (limit {args.max_angular_speed:g}); RCM max "
        f"{1e3 * max(rcm[1:]):.4f} mm"
    )
    assert w_max <= args.max_angular_speed + 1e-6, "the user limit was not held"
    assert px < 0.1 * offset0 * K.fx, "the tool tip did not come to the centre"
    assert max(rcm[1:]) < 0.1e-3, "the RCM was not held"


if __name__ == "__main__":
    main()
