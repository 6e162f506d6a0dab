"""03 - Embedding the controller in a 1 kHz loop, with a fake robot and a fake camera.

What a lab writes around `LaparoscopeController`: read the joint state, hand a camera
target to `track` at camera rate, call `step` every millisecond, send the command, watch
the diagnostics. The "robot" here is a joint servo with a first-order lag and measurement
noise; the "camera" projects a moving point of the operative field into the image.

    python examples/03_embed_controller_loop.py [--problem panda] [--seconds 2] [--hierarchy hqp]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from rcmctl import LaparoscopeController, Problem, Target, project


class FakeRobot:
    """A position-controlled arm: each tick its servo covers `tracking` of the commanded step
    (a real servo lags a little), and the encoders read with `noise` [rad] of noise."""

    def __init__(self, robot, q0: np.ndarray, tracking=0.95, noise=1e-6, seed=0):
        self.robot, self.q, self.tracking, self.noise = robot, q0.copy(), tracking, noise
        self.rng = np.random.default_rng(seed)

    def read(self) -> np.ndarray:
        return self.robot.integrate(self.q, self.noise * self.rng.standard_normal(self.robot.nv))

    def command(self, q_cmd: np.ndarray) -> None:
        self.q = self.robot.integrate(self.q, self.tracking * self.robot.difference(self.q, q_cmd))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", default="panda")
    ap.add_argument("--hierarchy", default="hqp", choices=["hqp", "pinv"])
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--camera-rate", type=float, default=30.0)
    args = ap.parse_args()

    dt = 1e-3  # [s] 1 kHz
    problem = Problem.load(args.problem)
    ctrl = LaparoscopeController.from_problem(problem, hierarchy=args.hierarchy, dt=dt)
    q = problem.q0_configuration(ctrl.robot)
    arm = FakeRobot(ctrl.robot, q)
    lam = ctrl.kinematics.lambda_at(q, ctrl.p_trocar).lam
    K = problem.intrinsics()
    # the point of interest: 8 cm in front of the camera at q0 and 2 cm to the side, drifting
    T0 = ctrl.kinematics.camera_pose(q)
    start = T0.translation + 0.08 * T0.rotation[:, 2] + 0.02 * T0.rotation[:, 0]
    drift = 0.005 * T0.rotation[:, 1]  # [m/s]

    ticks, every = round(args.seconds / dt), round(1.0 / (args.camera_rate * dt))
    rcm, pixel_err, tick_us, stops = [], [], [], 0
    for k in range(ticks):
        t = k * dt
        q = arm.read()
        if k % every == 0:  # a camera frame: the target in pixels, as perception reports it
            target_w = start + drift * t
            pixel, depth = project(target_w, ctrl.kinematics.camera_pose(q), K)
            # a stereo or depth camera knows the depth; a monocular one passes depth=None
            # and the controller back-projects at its working distance
            ctrl.track(Target(pixel=pixel, depth=depth, stamp=t), q, lam)
            pixel_err.append(float(np.hypot(pixel[0] - K.cx, pixel[1] - K.cy)))
        t0 = time.perf_counter()
        cmd = ctrl.step(q, lam)
        tick_us.append(1e6 * (time.perf_counter() - t0))
        d = cmd.diagnostics
        rcm.append(d.rcm_error)
        if d.stopped:
            stops += 1
            print(f"stop at t={t:.3f} s: {d.reason}")
            break
        arm.command(cmd.q_next)
        lam = cmd.lam_next  # lambda is virtual: the controller integrates it
    print(
        f"{args.hierarchy} on {problem.name}: {len(rcm)} ticks, RCM max {1e3 * max(rcm):.4f} mm, "
        f"centring error {pixel_err[0]:.1f} px -> {pixel_err[-1]:.1f} px, "
        f"step median {np.median(tick_us):.0f} us, p99 {np.percentile(tick_us, 99):.0f} us, "
        f"stops {stops}"
    )
    if stops or not all(np.isfinite(rcm)) or not pixel_err[-1] < 0.5 * pixel_err[0]:
        raise SystemExit("the loop stopped or did not recentre the target")


if __name__ == "__main__":
    main()
