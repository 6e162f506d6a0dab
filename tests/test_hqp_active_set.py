"""The HQP's exact level-1 active-set solver (`rcmctl.control.solvers.active_set`)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rcmctl.control import _jit
from rcmctl.control.limits import LimitKind, LimitRows
from rcmctl.control.solvers import HierarchyProblem, HqpSolver
from rcmctl.control.solvers import active_set as AS
from rcmctl.control.solvers._proxqp import proxqp

ROOT = Path(__file__).resolve().parents[1]


def _objective(J, v, reg):
    c = 1.0 / max(1.0, float(np.max(np.sum(J * J, axis=1))))
    H = c * J.T @ J + reg * np.eye(J.shape[1])
    g = -c * J.T @ v
    return H, g


def _proxqp_ref(J, v, reg, G, h, eps=1e-12):
    """ProxQP dense at a tight tolerance (the reference)."""
    H, g = _objective(J, v, reg)
    n, m = J.shape[1], h.shape[0]
    qp = proxqp.dense.QP(n, 0, m, False)
    s = qp.settings
    s.eps_abs, s.eps_rel, s.max_iter, s.max_iter_in = eps, 0.0, 5000, 5000
    qp.init(H, g, None, None, G, np.full(m, -np.inf), h)
    qp.solve()
    return np.array(qp.results.x), qp.results.info.status


def _random_lsi(rng, n=8, mJ=6, m=30, scale=1.0):
    J = rng.normal(size=(mJ, n))
    v = scale * rng.normal(size=mJ)
    G = rng.normal(size=(m, n))
    h = rng.uniform(0.0, 0.3, size=m)
    return J, v, G, h


def _level1(J, v, reg, G, h, start=None, max_iter=64, fn=AS.level1):
    n = J.shape[1]
    x = np.empty(n)
    W = np.empty(n, dtype=np.int64)
    use = start is not None
    st, it, k = fn(J, v, reg, G, h, start if use else x, use, max_iter, x, W, 0)
    return x, st, it, W[:k]


@pytest.mark.parametrize("reg", [1e-4, 1e-9])
def test_random_problems_match_tight_proxqp(reg):
    """Random strictly convex LSI problems (8 variables, 6 task rows, 30 general rows, the
    HQP's level-1 shape): the active-set optimum is feasible, its objective is the tight
    ProxQP reference's up to rounding, and with a well-conditioned Hessian (reg 1e-4) the
    points agree. With reg 1e-9 the objective is flat to 1e-9 along the task's null space,
    where a 1e-12 objective tolerance still leaves the points 1e-6 apart: there the optimum
    is checked by its KKT conditions (stationarity with non-negative multipliers)."""
    rng = np.random.default_rng(3)
    active_seen = 0
    for _ in range(60):
        J, v, G, h = _random_lsi(rng)
        x, st, _, W = _level1(J, v, reg, G, h)
        assert st == AS.SOLVED
        assert np.all(G @ x <= h + 1e-12)
        H, g = _objective(J, v, reg)
        xr, rst = _proxqp_ref(J, v, reg, G, h)
        if rst == proxqp.PROXQP_SOLVED:

            def f(z, H=H, g=g):
                return 0.5 * z @ H @ z + g @ z

            assert f(x) <= f(xr) + 1e-10 * (1.0 + abs(f(xr)))
            if reg == 1e-4:
                np.testing.assert_allclose(x, xr, atol=1e-7)
        # KKT: H x + g + G_W^T mu = 0, mu >= 0, on the working rows
        grad = H @ x + g
        if W.size:
            active_seen += 1
            np.testing.assert_allclose(G[W] @ x, h[W], atol=1e-12)
            mu, *_ = np.linalg.lstsq(G[W].T, -grad, rcond=None)
            assert np.all(mu >= -1e-9)
            np.testing.assert_allclose(G[W].T @ mu, -grad, atol=1e-9)
        else:
            np.testing.assert_allclose(grad, 0.0, atol=1e-9)
    assert active_seen > 40  # the rows bind on most of them


@pytest.mark.parametrize("fn", [AS.level1, _jit.python_function(AS.level1)])
def test_a_working_set_guess_gives_the_optimum_in_one_subproblem(fn):
    """`lsi`'s guess (the last tick's working set): the right set returns the cold
    optimum in one subproblem, also after a small change of the problem (the next tick);
    a wrong, partial, duplicated or out-of-range guess changes nothing (the cold
    iteration runs)."""
    rng = np.random.default_rng(23)
    n = 8
    checked = 0
    for _ in range(40):
        J, v, G, h = _random_lsi(rng)
        _, st0, _, W0 = _level1(J, v, 1e-9, G, h, fn=fn)
        assert st0 == AS.SOLVED
        if W0.size < 2:
            continue
        checked += 1
        v2 = v + 1e-4 * rng.normal(size=v.shape)  # the next tick: same active rows
        xc, _, _, Wc = _level1(J, v2, 1e-9, G, h, fn=fn)
        wrong = np.array([i for i in range(G.shape[0]) if i not in W0][: W0.size])
        for guess, hit in ((W0, True), (W0[:1], False), (wrong, False),
                           (np.r_[W0[:1], W0[:1]], False), (np.r_[W0[:1], 99], False)):  # fmt: skip
            x = np.empty(n)
            W = np.zeros(n, dtype=np.int64)
            W[: guess.size] = guess
            st, it, k = fn(J, v2, 1e-9, G, h, x, False, 64, x, W, guess.size)
            assert st == AS.SOLVED
            np.testing.assert_allclose(x, xc, rtol=0.0, atol=1e-10)
            assert sorted(W[:k].tolist()) == sorted(Wc.tolist())
            if hit and sorted(guess.tolist()) == sorted(Wc.tolist()):
                assert it == 1  # one subproblem
    assert checked > 10


def test_duplicate_zero_and_degenerate_rows():
    """Duplicated binding rows, zero (padding) rows and rows tight at the start (h = 0,
    a degenerate vertex) give the same optimum as the problem without the copies."""
    rng = np.random.default_rng(5)
    for _ in range(20):
        J, v, G, h = _random_lsi(rng, m=12)
        x0, st0, _, _ = _level1(J, v, 1e-6, G, h)
        assert st0 == AS.SOLVED
        G2 = np.vstack([G, G, np.zeros((4, 8)), G[:3] * 2.0])
        h2 = np.concatenate([h, h, np.full(4, 1e10), h[:3] * 2.0])
        x, st, _, W = _level1(J, v, 1e-6, G2, h2)
        assert st == AS.SOLVED
        np.testing.assert_allclose(x, x0, atol=1e-10)
        assert len(set(W.tolist())) == W.size <= 8
        # h = 0 on some rows: the start x = 0 sits on them
        h3 = h.copy()
        h3[:4] = 0.0
        x3, st3, _, _ = _level1(J, v, 1e-6, G, h3)
        xr, rst = _proxqp_ref(J, v, 1e-6, G, h3)
        assert st3 == AS.SOLVED and rst == proxqp.PROXQP_SOLVED
        np.testing.assert_allclose(x3, xr, atol=1e-7)


def test_negative_h_starts_from_the_min_norm_point():
    """Rows with h < 0 (the robot beyond a limit, e.g. inside a collision margin): x = 0
    is infeasible, the start is the minimum-norm point on those rows (`min_norm_start`),
    and the optimum matches the tight ProxQP reference."""
    rng = np.random.default_rng(7)
    solved = 0
    for _ in range(20):
        J, v, G, h = _random_lsi(rng, m=20)
        h[:2] = -0.01
        x, st, _, _ = _level1(J, v, 1e-4, G, h)
        xr, rst = _proxqp_ref(J, v, 1e-4, G, h)
        if rst != proxqp.PROXQP_SOLVED:
            continue
        assert st == AS.SOLVED
        solved += 1
        assert np.all(G @ x <= h + 1e-12)
        np.testing.assert_allclose(x, xr, atol=1e-7)
    assert solved > 10


def test_no_feasible_start_and_the_cap():
    """Conflicting rows (x_0 >= 0.2 and x_0 <= 0.1) or a zero row with h < 0: no start
    (NO_START; a given start that breaks a row is not used); the iteration cap reports
    MAX_ITER."""
    rng = np.random.default_rng(7)
    J, v, G, h = _random_lsi(rng, m=20)
    G[0], h[0] = 0.0, -0.01
    _, st, _, _ = _level1(J, v, 1e-9, G, h)
    assert st == AS.NO_START
    G2 = np.vstack([G[1:], np.eye(8)[:1], -np.eye(8)[:1]])
    h2 = np.concatenate([h[1:], [0.1, -0.2]])
    _, st, _, _ = _level1(J, v, 1e-9, G2, h2, start=np.full(8, 1e3))
    assert st == AS.NO_START
    J, v, G, h = _random_lsi(rng, m=20, scale=10.0)
    _, st, it, _ = _level1(J, v, 1e-9, G, h, max_iter=1)
    assert st == AS.MAX_ITER and it == 1


def _velocity_rows(n, lo, hi, h_lo=None):
    G = np.vstack([np.eye(n), -np.eye(n)])
    h = np.concatenate([np.full(n, hi), np.full(n, -lo) if h_lo is None else h_lo])
    labels = tuple(f"velocity:x{i}:upper" for i in range(n)) + tuple(
        f"velocity:x{i}:lower" for i in range(n)
    )
    return LimitRows(G, h, labels, (LimitKind.VELOCITY,) * (2 * n))


def test_hqp_without_a_feasible_start_falls_back_to_proxqp():
    """Conflicting limits (x_0 >= 0.2 and x_0 <= 0.1: no feasible point, no start) go to
    ProxQP's closest-feasible solve, as without the active-set solver; a tick whose h is
    negative on one row but feasible stays exact."""
    rng = np.random.default_rng(11)
    n = 8
    J1, v1 = rng.normal(size=(6, n)), rng.normal(size=6)
    h_lo = np.full(n, 0.1)
    h_lo[0] = -0.2  # x_0 >= 0.2
    rows = _velocity_rows(n, -0.1, 0.1, h_lo)
    p = HierarchyProblem((J1,), (v1,), rows, n)
    new, old = HqpSolver(), HqpSolver(active_set=False)
    a, b = new.solve_problem(p), old.solve_problem(p)
    assert len(new._qps) == 1  # ProxQP ran
    assert a.status == b.status and a.status[0] != "solved"
    np.testing.assert_allclose(a.xi_dot, b.xi_dot, atol=1e-12)
    # feasible limits with a negative h: x_0 >= 0.05 (0 breaks it): the active-set solver
    # starts from the min-norm point on that row
    h_lo[0] = -0.05
    rows = _velocity_rows(n, -0.1, 0.1, h_lo)
    p = HierarchyProblem((J1,), (v1,), rows, n)
    s = HqpSolver()
    sol = s.solve_problem(p)
    assert s._qps == [] and sol.status == ("solved",)
    ref = HqpSolver(active_set=False, eps_abs=1e-12, max_iter=2000).solve_problem(p)
    np.testing.assert_allclose(sol.xi_dot, ref.xi_dot, atol=1e-6)
    assert sol.xi_dot[0] >= 0.05 - 1e-12


def test_cascade_matches_the_general_cascade(monkeypatch):
    """The one-call constrained cascade (`active_set.cascade`: 2-variable and 1-variable
    reduced levels in the kernel) returns the general cascade's point, residuals and
    active rows (the same solver with the fused call refused: level 1 by the active-set
    solver, the reduced levels by `_reduced_level`) on random 3-level problems with
    binding velocity limits."""
    import rcmctl.control.solvers.hqp as hqp_mod

    rng = np.random.default_rng(13)
    n, bound = 8, 0.15
    rows = _velocity_rows(n, -bound, bound)
    problems = []
    for _ in range(30):
        Js = (rng.normal(size=(6, n)), rng.normal(size=(1, n)), rng.normal(size=(1, n)))
        vs = (rng.normal(size=6), rng.normal(size=1), rng.normal(size=1))
        problems.append(HierarchyProblem(Js, vs, rows, n))
    fused = [HqpSolver().solve_problem(p) for p in problems]
    calls = []

    def refuse(*args):
        calls.append(1)
        return 9, 0

    monkeypatch.setattr(hqp_mod.active_set, "cascade", refuse)
    general = [HqpSolver().solve_problem(p) for p in problems]
    assert len(calls) > 20  # the limits bound on most problems
    for a, b in zip(fused, general, strict=True):
        np.testing.assert_allclose(a.xi_dot, b.xi_dot, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.residuals, b.residuals, rtol=0, atol=1e-12)
        assert a.active_limits == b.active_limits and a.status == b.status
        assert np.all(np.abs(a.xi_dot) <= bound + 1e-12)


_PY = r"""
import json, sys
import numpy as np
from rcmctl.control import _jit
from rcmctl.control.solvers import active_set as AS
rng = np.random.default_rng(17)
out = []
for _ in range(15):
    J = rng.normal(size=(6, 8)); v = rng.normal(size=6)
    G = rng.normal(size=(25, 8)); h = rng.uniform(0.0, 0.3, size=25)
    x = np.empty(8); W = np.empty(8, dtype=np.int64)
    st, it, k = AS.level1(J, v, 1e-9, G, h, x, False, 64, x, W, 0)
    out.append([st, it, sorted(W[:k].tolist()), x.tolist()])
print(json.dumps({"jit": _jit.ENABLED, "out": out}))
"""


def _run(no_jit: bool) -> dict:
    env = dict(os.environ, RCMCTL_NO_JIT="1" if no_jit else "0")
    res = subprocess.run(
        [sys.executable, "-c", _PY], capture_output=True, text=True, env=env, cwd=ROOT, check=True
    )
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_plain_python_path_is_lockstep_with_the_compiled_one():
    """RCMCTL_NO_JIT=1 runs the same active-set code as plain Python: same statuses,
    iterations and working sets, points within 1e-12."""
    if not _jit.ENABLED:
        pytest.skip("numba is not available: only the plain-Python path exists")
    fast, slow = _run(False), _run(True)
    assert fast["jit"] and not slow["jit"]
    for a, b in zip(fast["out"], slow["out"], strict=True):
        assert a[:3] == b[:3]
        np.testing.assert_allclose(a[3], b[3], atol=1e-12)


_DUPLICATE = r"""
import json, sys
import numpy as np
from rcmctl.control import _jit
from rcmctl.control.solvers import active_set as AS
d = json.load(open("tests/data/lsi_duplicate_row.json"))
A, b, G, h = (np.array([float.fromhex(x) for x in d[k]["hex"]]).reshape(d[k]["shape"])
              for k in ("A", "b", "G", "h"))
n = A.shape[1]
x = np.zeros(n)
W = np.zeros(n, dtype=np.int64)
st, it, k = AS.lsi(A, b, G, h, x, 64, W, 0)
print(json.dumps({"jit": _jit.ENABLED, "st": int(st), "k": int(k), "n": n}))
"""


@pytest.mark.parametrize("no_jit", [False, True])
def test_a_row_dependent_on_a_full_working_set_stops_the_iteration(no_jit):
    """A recorded problem (4 variables, 11 rows, row 1 = 2 x row 0 with h_1 = 2 h_0, the
    start x = 0 feasible) where rounding lets a row block a step after n rows are in the
    working set: `lsi` reports SINGULAR (the HQP then runs its general cascade) instead of
    writing past its n-entry working set (heap corruption compiled, IndexError in plain
    Python), in both builds."""
    env = dict(os.environ, RCMCTL_NO_JIT="1" if no_jit else "0")
    res = subprocess.run(
        [sys.executable, "-c", _DUPLICATE], capture_output=True, text=True, env=env, cwd=ROOT
    )
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["jit"] is (not no_jit)
    assert out["st"] == AS.SINGULAR and out["k"] <= out["n"]
