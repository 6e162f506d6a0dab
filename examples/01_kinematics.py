"""01 - Kinematics: a robot with a laparoscope, the virtual-axis RCM and its Jacobian.

Loads a bundled robot (or a URDF path), clamps a 0.35 m forward-viewing scope to its
flange (--mount-frame; default: a bundled robot's flange, for a URDF path the model's last
link), finds the shaft point closest to the trocar (lambda) and checks the RCM Jacobian
J_rcm (3, nv + 1) against central finite differences.

    python examples/01_kinematics.py [--robot panda|xarm7|PATH.urdf] [--mount-frame NAME] [--seed 0]
"""

from __future__ import annotations

import argparse

import numpy as np
import pinocchio as pin

from rcmctl import Laparoscope, RcmKinematics, load_robot


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="panda", help="bundled robot name or URDF path")
    ap.add_argument(
        "--mount-frame",
        metavar="NAME",
        help="frame the scope is clamped to (default: the bundled robot's flange, "
        "else the model's last link)",
    )
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    robot = load_robot(args.robot)  # grippers' fingers are locked for the bundled names
    links = [f.name for f in robot.model.frames if f.type == pin.FrameType.BODY]
    mount = args.mount_frame
    if mount is None:
        # a URDF path has no default mount frame: take the last link (the tip of a chain)
        mount = robot.default_mount_frame or links[-1]
        print(f"mount frame: {mount} (pass --mount-frame NAME for another)")
    if not robot.model.existFrame(mount):
        ap.error(f"--mount-frame {mount!r} is not a frame of {robot.name}; its links: {links}")
    kin = RcmKinematics(robot, Laparoscope(mount, length=0.35))
    q = robot.random_configuration(np.random.default_rng(args.seed))
    state = kin.state(q)
    p_trocar = kin.p_rcm(q, 0.7) + np.array([0.001, -0.002, 0.0])  # near the shaft
    at = state.lambda_at(p_trocar)
    print(f"{robot.name}: nq={robot.nq}, nv={robot.nv}, scope on {kin.scope.mount_frame}")
    print(f"lambda {at.lam:.4f}, trocar {at.distance * 1e3:.3f} mm from the shaft line")

    # J_rcm against central differences on xi = [q; lambda] (q on the manifold)
    J = state.jacobian(at.lam)
    h, n = 1e-6, robot.nv + 1
    J_fd = np.zeros((3, n))
    for k in range(n):
        e = np.zeros(n)
        e[k] = h
        plus = kin.p_rcm(robot.integrate(q, e[:-1]), at.lam + e[-1])
        minus = kin.p_rcm(robot.integrate(q, -e[:-1]), at.lam - e[-1])
        J_fd[:, k] = (plus - minus) / (2 * h)
    err = np.abs(J - J_fd).max()
    print(f"J_rcm {J.shape}: max |J - J_fd| = {err:.2e}")
    if not err < 1e-6:
        raise SystemExit(f"Jacobian check failed: {err}")


if __name__ == "__main__":
    main()
