"""CasADi kinematics built by walking the pinocchio model agree with pinocchio to 1e-10."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from rcmctl import RcmKinematics
from rcmctl.kinematics.symbolic import SymbolicKinematics

from .conftest import make_kinematics, random_configurations

TOL = 1e-10


@pytest.fixture(scope="module")
def symbolic_cache() -> dict[int, SymbolicKinematics]:
    return {}


def test_mixed_urdf_exercises_every_joint_type(mixed_urdf) -> None:
    kin = make_kinematics("mixed", mixed_urdf)
    kinds = {kin.robot.model.joints[j].shortname() for j in range(1, kin.robot.model.njoints)}
    assert kinds == {
        "JointModelRZ",
        "JointModelRevoluteUnaligned",
        "JointModelPX",
        "JointModelRUBY",
        "JointModelPrismaticUnaligned",
        "JointModelRX",
        "JointModelRevoluteUnboundedUnaligned",
    }


def test_symbolic_functions_match_pinocchio(
    kin: RcmKinematics, symbolic_cache: dict[int, SymbolicKinematics]
) -> None:
    sym = symbolic_cache.setdefault(id(kin), SymbolicKinematics(kin))
    rng = np.random.default_rng(7)
    for q in random_configurations(kin, 6, seed=11):
        lam = float(rng.uniform(0.0, 1.0))
        s = kin.state(q)
        checks = {
            "p_ee": (sym.p_ee(q), s.p_ee),
            "p_cam": (sym.p_cam(q), s.p_cam),
            "R_cam": (sym.R_cam(q), s.R_cam_world),
            "u": (sym.u(q), s.u),
            "J_u": (sym.J_u(q), s.J_u),
            "p_rcm": (sym.p_rcm(q, lam), s.p_rcm(lam)),
            "J_rcm": (sym.J_rcm(q, lam), s.jacobian(lam)),
        }
        for name, (got, want) in checks.items():
            got = np.asarray(ca.DM(got)).reshape(np.shape(want))
            assert np.max(np.abs(got - want)) <= TOL, name


def test_angle_chart_matches_robot_configuration(
    kin: RcmKinematics, symbolic_cache: dict[int, SymbolicKinematics]
) -> None:
    sym = symbolic_cache.setdefault(id(kin), SymbolicKinematics(kin))
    theta = ca.SX.sym("theta", kin.nv)
    f = ca.Function("q_of_theta", [theta], [sym.configuration_from_angles(theta)])
    rng = np.random.default_rng(3)
    angles = rng.uniform(-1.0, 1.0, kin.nv)
    np.testing.assert_allclose(
        np.asarray(f(angles)).ravel(), kin.robot.configuration(angles), atol=1e-15
    )


def test_symbolic_functions_are_differentiable_inside_an_nlp() -> None:
    """A tiny IPOPT problem on the symbolic p_rcm: the functions compose with nlpsol."""
    kin = make_kinematics("panda")
    sym = SymbolicKinematics(kin)
    q0 = kin.robot.neutral()
    target = kin.p_rcm(q0, 0.5) + np.array([0.01, -0.01, 0.005])
    x = ca.SX.sym("x", kin.nv)
    e = sym.p_rcm(x, 0.5) - target
    solver = ca.nlpsol(
        "s", "ipopt", {"x": x, "f": ca.dot(e, e)}, {"ipopt.print_level": 0, "print_time": 0}
    )
    res = solver(x0=q0)
    assert float(res["f"]) < 1e-12
    np.testing.assert_allclose(kin.p_rcm(np.asarray(res["x"]).ravel(), 0.5), target, atol=1e-6)
