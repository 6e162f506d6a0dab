"""Initial-configuration optimization: constraint, ordering of scores, the smooth score
formulation against numpy's SVD, exact gradients, and the infeasible / too-few-DoF paths."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from rcmctl import Problem
from rcmctl.errors import InfeasibleProblem, InvalidValue
from rcmctl.initconf import InitConfig, InitConfProblem, solve_initial_configuration

from .conftest import make_kinematics


@pytest.fixture(scope="module", params=["panda", "xarm7"])
def solved(request: pytest.FixtureRequest):
    problem = Problem.load(request.param)
    kin = problem.kinematics()
    q0 = problem.q0_configuration(kin.robot)
    result = solve_initial_configuration(kin, q0, problem.p_trocar)
    return problem, kin, result


def test_q_star_keeps_the_scope_pose_within_limits_and_improves(solved) -> None:
    problem, kin, r = solved
    prob = InitConfProblem(kin, problem.q0_configuration(kin.robot), problem.p_trocar)
    theta = np.asarray(r.q_star.angles)
    assert np.linalg.norm(prob.e_ini(theta)) <= 1e-8
    assert kin.robot.limit_violations(kin.robot.configuration(theta)) == []
    assert r.q_star.metrics.score >= r.best_seed.metrics.score
    assert r.best_seed.metrics.score >= r.q0.metrics.score - 1e-12
    # the shaft still passes through the trocar at the same insertion
    at = kin.lambda_at(kin.robot.configuration(theta), problem.p_trocar)
    assert at.distance <= 1e-6 and at.lam == pytest.approx(r.lambda_trocar, abs=1e-6)
    # on the bundled problems the search finds a strictly better posture
    assert r.q_star.metrics.score > r.q0.metrics.score + 0.02
    assert r.seeds_failed == 0 and r.seeds_total == 81


def test_reported_metrics_match_an_independent_recomputation(solved) -> None:
    _, kin, r = solved
    q = kin.robot.configuration(r.q_star.angles)
    s = kin.state(q)
    J_rcm = s.jacobian(r.lambda_trocar)
    N = np.linalg.svd(J_rcm)[2][3:].T
    sv = np.linalg.svd(np.hstack([s.J_u, np.zeros((3, 1))]) @ N, compute_uv=False)
    assert r.q_star.metrics.sigma_min == pytest.approx(sv[1], rel=1e-9)
    assert r.q_star.metrics.kappa == pytest.approx(sv[0] / sv[1], rel=1e-9)
    assert sv[2] < 1e-9  # rank 2: u is a unit vector
    theta = np.asarray(r.q_star.angles)
    lo, hi = kin.robot.lower, kin.robot.upper
    margin = np.min(np.minimum(theta - lo, hi - theta) / ((hi - lo) / 2))
    assert r.q_star.metrics.margin == pytest.approx(margin, abs=1e-12)


def test_closed_form_sigma_and_kappa_match_numpy_svd() -> None:
    problem = Problem.load("panda")
    kin = problem.kinematics()
    prob = InitConfProblem(kin, problem.q0_configuration(kin.robot), problem.p_trocar)
    nlp = prob.nlp()
    rng = np.random.default_rng(5)
    for _ in range(20):
        theta = kin.robot.angles(kin.robot.random_configuration(rng))
        sv = np.linalg.svd(prob.J_rot(theta), compute_uv=False)
        assert float(nlp["sigma_min"](theta)) == pytest.approx(sv[1], rel=1e-7, abs=1e-9)
        assert float(nlp["kappa"](theta)) == pytest.approx(sv[0] / sv[1], rel=1e-6)


def test_ipopt_gradient_matches_finite_differences() -> None:
    problem = Problem.load("xarm7")
    kin = problem.kinematics()
    prob = InitConfProblem(kin, problem.q0_configuration(kin.robot), problem.p_trocar)
    nlp = prob.nlp()
    rng = np.random.default_rng(9)
    h = 1e-6
    for _ in range(5):
        x = np.r_[kin.robot.angles(kin.robot.random_configuration(rng)), 0.3]
        g = np.asarray(nlp["gradient"](x)).ravel()
        fd = np.array(
            [
                (float(nlp["objective"](x + h * e)) - float(nlp["objective"](x - h * e))) / (2 * h)
                for e in np.eye(x.size)
            ]
        )
        np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-7)
        assert np.all(np.isfinite(g))


def test_objective_is_minus_the_score_on_the_manifold(solved) -> None:
    problem, kin, r = solved
    prob = InitConfProblem(kin, problem.q0_configuration(kin.robot), problem.p_trocar)
    nlp = prob.nlp()
    theta = np.asarray(r.q_star.angles)
    f = float(nlp["objective"](np.r_[theta, r.q_star.metrics.margin]))
    assert -f == pytest.approx(r.q_star.metrics.score, abs=1e-9)
    g = np.asarray(ca.Function("g", [nlp["x"]], [nlp["g"]])(np.r_[theta, r.q_star.metrics.margin]))
    assert np.max(np.abs(g[:5])) <= 1e-8  # the 5 equalities hold at q*


def test_six_dof_robot_runs_a_one_dimensional_search() -> None:
    kin = make_kinematics("ur5")
    q0 = kin.robot.configuration([0.3, -1.2, 1.5, -1.9, -1.57, 0.2])
    trocar = kin.p_rcm(q0, 0.7)
    r = solve_initial_configuration(kin, q0, trocar, InitConfig(grid=7))
    assert r.seeds_total == 7 and len(r.grid_beta) == 1
    assert r.q_star.metrics.e_ini <= 1e-8
    assert kin.robot.limit_violations(kin.robot.configuration(r.q_star.angles)) == []
    assert r.q_star.metrics.score >= r.best_seed.metrics.score >= r.q0.metrics.score - 1e-12


def test_e_ini_jacobian_matches_finite_differences() -> None:
    for name in ("panda", "kinova"):
        kin = make_kinematics(name)
        rng = np.random.default_rng(17)
        q0 = kin.robot.random_configuration(rng)
        prob = InitConfProblem(kin, q0, kin.p_rcm(q0, 0.6))
        for _ in range(5):
            theta = kin.robot.angles(kin.robot.random_configuration(rng))
            h = 1e-6
            fd = np.stack(
                [
                    (prob.e_ini(theta + h * e) - prob.e_ini(theta - h * e)) / (2 * h)
                    for e in np.eye(kin.nv)
                ],
                axis=1,
            )
            np.testing.assert_allclose(prob.J_ini(theta), fd, atol=1e-7)


def test_failed_ipopt_returns_the_best_seed_and_says_so() -> None:
    problem = Problem.load("panda")
    kin = problem.kinematics()
    q0 = problem.q0_configuration(kin.robot)
    r = solve_initial_configuration(kin, q0, problem.p_trocar, InitConfig(ipopt_max_iter=1))
    assert r.solver_success is False and r.solver_status == "Maximum_Iterations_Exceeded"
    assert r.used == "best_seed"
    assert r.q_star == r.best_seed


def test_singular_candidates_are_infeasible() -> None:
    problem = Problem.load("panda")
    kin = problem.kinematics()
    q0 = problem.q0_configuration(kin.robot)
    # a tolerance above every singular value makes every candidate count as singular
    with pytest.raises(InfeasibleProblem, match="singular for scope rotation"):
        solve_initial_configuration(kin, q0, problem.p_trocar, InitConfig(sigma_tol=10.0))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"grid": 2.5}, "grid must be an integer"),
        ({"grid": 0}, "grid must be an integer >= 1"),
        ({"projection_iters": 0}, "projection_iters must be an integer >= 1"),
        ({"w_kappa": float("nan")}, "w_kappa must be finite"),
        ({"radius": -1.0}, "radius must be > 0"),
        ({"ipopt_max_iter": -1}, "ipopt_max_iter must be an integer >= 0"),
    ],
)
def test_bad_settings_are_named(kwargs: dict, message: str) -> None:
    with pytest.raises(InvalidValue, match=message):
        InitConfig(**kwargs)


def test_continuous_joint_robot_runs() -> None:
    kin = make_kinematics("kinova")
    q0 = kin.robot.configuration([0.3, 2.5, 1.5, -1.9, 2.2, 0.2])
    r = solve_initial_configuration(kin, q0, kin.p_rcm(q0, 0.7), InitConfig(grid=5))
    assert r.q_star.metrics.e_ini <= 1e-8
    assert r.q_star.metrics.score >= r.best_seed.metrics.score >= r.q0.metrics.score - 1e-12


def test_fewer_than_six_joints_is_a_clear_error() -> None:
    from rcmctl import Laparoscope, RcmKinematics, load_robot

    robot = load_robot(
        "panda",
        locked_joints=[
            "panda_joint6",
            "panda_joint7",
            "panda_finger_joint1",
            "panda_finger_joint2",
        ],
    )
    kin = RcmKinematics(robot, Laparoscope("panda_link8", 0.35))
    q0 = robot.neutral()
    with pytest.raises(InvalidValue, match="has 5 joints.*at least 6"):
        solve_initial_configuration(kin, q0, kin.p_rcm(q0, 0.7))


def test_trocar_off_the_shaft_is_infeasible() -> None:
    problem = Problem.load("panda")
    kin = problem.kinematics()
    with pytest.raises(InfeasibleProblem, match=r"49\.\d+ mm from the shaft"):
        solve_initial_configuration(kin, problem.q0_configuration(kin.robot), [0.5, 0.1, 0.25])


def test_unreachable_pose_within_limits_is_infeasible() -> None:
    """q0 out of limits with the limits tightened around it: no seed can be projected."""
    from rcmctl import Laparoscope, RcmKinematics, load_robot

    limits = {f"panda_joint{i}": (-0.05, 0.05) for i in (1, 3, 5, 7)}
    robot = load_robot("panda", position_limits=limits)
    kin = RcmKinematics(robot, Laparoscope("panda_link8", 0.35))
    q0 = Problem.load("panda").q0_configuration(robot)  # joint1 = 0.895: outside
    with pytest.raises(InfeasibleProblem, match="none of the 81 seeds"):
        solve_initial_configuration(kin, q0, Problem.load("panda").p_trocar)


def test_the_config_module_imports_without_casadi() -> None:
    import subprocess
    import sys

    code = (
        "import sys, rcmctl.initconf.config as c; c.InitConfig(); "
        "from rcmctl.initconf import InitConfig, InitResult; "
        "print('casadi' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_the_steps_compose_to_the_solve() -> None:
    """seed_grid -> project_seeds -> select_best -> solve_nlp -> accept gives the solve's q*,
    and accept keeps the best seed when IPOPT reports a failure."""
    from rcmctl.initconf.nlp import IpoptOutcome, solve_nlp
    from rcmctl.initconf.solve import accept, project_seeds, seed_grid, select_best

    problem = Problem.load("xarm7")
    kin = problem.kinematics()
    q0 = problem.q0_configuration(kin.robot)
    cfg = InitConfig(grid=3)
    prob = InitConfProblem(kin, q0, problem.p_trocar, cfg)
    basis = prob.null_basis()
    alphas, betas = seed_grid(cfg, basis)
    np.testing.assert_allclose(alphas, [-2.0, 0.0, 2.0])
    seeds = project_seeds(prob, basis, alphas, betas)
    assert seeds.total == 9 and len(seeds.feasible) + seeds.failed == 9
    best = select_best(prob, seeds, prob.metrics(prob.theta0))
    assert best.metrics.score == max(s for s, *_ in seeds.feasible)
    outcome = solve_nlp(prob, prob.nlp(), np.asarray(best.angles))
    star, used = accept(prob, basis, best, outcome)
    r = solve_initial_configuration(kin, q0, problem.p_trocar, cfg)
    assert (star, used) == (r.q_star, r.used) and best == r.best_seed
    failed = IpoptOutcome(outcome.theta, "Infeasible_Problem_Detected", False, 3)
    assert accept(prob, basis, best, failed) == (best, "best_seed")
    assert seed_grid(InitConfig(grid=1), basis)[0].tolist() == [0.0]
    assert seed_grid(cfg, basis[:, :1])[1].tolist() == [0.0]  # 1-D null space: beta = 0


def _fake_problem(theta0, q0_score, q0_feasible=True):
    from types import SimpleNamespace

    return SimpleNamespace(
        config=SimpleNamespace(projection_tol=1e-10),
        robot=SimpleNamespace(limit_violations=lambda q: [] if q0_feasible else ["j"]),
        q0=np.zeros(2),
        theta0=np.asarray(theta0, dtype=float),
        metrics=lambda theta: SimpleNamespace(score=float(theta[0])),
    ), SimpleNamespace(e_ini=0.0, score=q0_score)


def test_seeds_tied_on_score_pick_the_one_nearest_theta0_whatever_their_order():
    """Two seeds whose scores differ by rounding (a roll about the shaft that leaves the
    score as it is): the one nearest theta0 wins in either order, so the last bit of the
    machine's BLAS does not pick q* (panda's joint 7 came out 1.199 or -0.300 rad)."""
    from rcmctl.initconf.solve import SeedSearch, select_best

    prob, q0m = _fake_problem([0.0, 0.0], q0_score=-1.0)
    near = (0.8320, np.array([0.1, 0.0]), 0.1, 0.0)
    far = (0.8320 + 1e-13, np.array([1.5, 0.0]), 1.5, 0.0)  # ahead by rounding only
    for order in ([near, far], [far, near]):
        seeds = SeedSearch(np.zeros(2), np.zeros(1), [[0.0, 0.0]], order, 0)
        assert select_best(prob, seeds, q0m).alpha == 0.1
    better = (0.8320 + 1e-6, np.array([1.5, 0.0]), 1.5, 0.0)  # ahead for real
    seeds = SeedSearch(np.zeros(2), np.zeros(1), [[0.0, 0.0]], [near, better], 0)
    assert select_best(prob, seeds, q0m).alpha == 1.5


def test_q0_wins_only_when_it_scores_above_every_seed_beyond_the_tie():
    from rcmctl.initconf.solve import SeedSearch, select_best

    seed = (0.5, np.array([0.3, 0.0]), 0.3, 0.0)
    seeds = SeedSearch(np.zeros(1), np.zeros(1), [[0.5]], [seed], 0)
    tie = _fake_problem([0.0, 0.0], q0_score=0.5 + 1e-13)
    assert select_best(tie[0], seeds, tie[1]).alpha == 0.3  # a tie keeps the seed
    ahead = _fake_problem([0.0, 0.0], q0_score=0.6)
    assert select_best(ahead[0], seeds, ahead[1]).angles == (0.0, 0.0)  # q0 itself
    empty = SeedSearch(np.zeros(1), np.zeros(1), [[None]], [], 1)
    assert select_best(ahead[0], empty, ahead[1]).angles == (0.0, 0.0)
    with pytest.raises(InfeasibleProblem):
        infeasible = _fake_problem([0.0, 0.0], q0_score=0.6, q0_feasible=False)
        select_best(infeasible[0], empty, infeasible[1])
