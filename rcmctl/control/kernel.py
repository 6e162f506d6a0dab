"""The control tick's numbers, compiled: kinematics, task rows, limit rows, the pinv solve.

One implementation of each equation of the tick: the built-in tasks (`RcmTask`,
`OrientationTask`, `InsertionTask`, `PostureTask`), the built-in limits
(`JointPositionLimit`, `VelocityLimit`, `InsertionLimit`), `ControlState`'s kinematics
and `PinvSolver` are Python objects of the public protocol whose numbers come from the
functions below; the controller's tick calls the fused entries (`build_rows`,
`limit_h`, `pinv_solve`) once each instead of one Python call per object. User tasks
and limits run in Python on top (their rows are appended to the kernel's).

The functions are numba-compiled (`rcmctl.control._jit`: cached per user) or, without
numba or with RCMCTL_NO_JIT=1, the same functions run as plain Python (much slower;
tested lockstep against the compiled path).

The robot is data: `pack_robot` packs the pinocchio model's joint table (type, parent,
q and v index, placement, axis; revolute, prismatic and continuous joints) and the two
scope frames into float arrays, so one compiled kernel serves every robot.

Layouts (row-major flat blocks):

    kinematics buffer kb (`kin_size(nv)`):
        p_ee (3) | p_cam (3) | R_base (9) | R_cam (9) | J_p_ee (3 x nv) | J_p_cam (3 x nv)
        | J_omega (3 x nv) | oMi (12 per joint: R 9, p 3) | z (3 per joint: world axis)
    joint table JT (nv, 19): type (0 revolute, 1 prismatic, 2 continuous), parent joint,
        idx_q, idx_v, placement R (9), placement p (3), axis (3)
    frames FR (2, 13): scope_base, scope_camera: parent joint, placement R (9), p (3)
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from rcmctl.control._jit import njit

Vec = NDArray[np.float64]

# kinematics buffer offsets
P_EE, P_CAM, R_BASE, R_CAM, J_START = 0, 3, 6, 15, 24
# joint types
REVOLUTE, PRISMATIC, CONTINUOUS = 0.0, 1.0, 2.0
# task codes of a level program (`build_rows`)
T_RCM, T_ORIENT, T_AXIS, T_INSERT, T_POSTURE = 0, 1, 2, 3, 4
TASK_ROWS = (3, 3, 2, 1, -1)  # rows per task (posture: nv)
# parameter vector P of `build_rows`
(
    PR_PT0,
    PR_PT1,
    PR_PT2,
    PR_KRCM,
    PR_WRCM,
    PR_KORI,
    PR_MAXW,
    PR_KAXIS,
    PR_KINS,
    PR_LREF,
    PR_LFF,
    PR_KPOST,
    PR_ORI_FF,
    PR_POST_FF,
    PR_RCM_MAX,
    PR_INS_MAX,
    PR_POST_MAX,
) = range(17)
N_PARAMS = 17
EPS = float(np.finfo(float).eps)
PREC2 = EPS ** (1.0 / 3.0)  # pinocchio TaylorSeriesExpansion<double>::precision<2>()
PREC3 = EPS ** (1.0 / 4.0)  # precision<3>()
# pinv_solve flags
F_FAILED = 1


@njit
def kin_size(nv: int) -> int:
    """Length of the kinematics buffer of a robot with nv (1-DoF) joints."""
    return J_START + 9 * nv + 15 * (nv + 1)


@njit
def _fast_kb(F, I, nv):
    """The kinematics buffer of the packed blocks (`pack_fast`): F's view of `kin_size`."""
    return F[I[I_KB] : I[I_KB] + kin_size(nv)]


def pack_robot(model, frame_base: int, frame_camera: int) -> tuple[Vec, Vec]:
    """(JT, FR): the joint table and the scope frames of a pinocchio model (see the module
    docstring); every joint must be revolute, prismatic or continuous (`Robot` checks)."""
    from rcmctl.kinematics.robot import _CONTINUOUS, _PRISMATIC, _REVOLUTE
    from rcmctl.kinematics.symbolic import _joint_axis

    nj = model.njoints
    JT = np.zeros((nj - 1, 19))
    for j in range(1, nj):
        jm = model.joints[j]
        kind = jm.shortname()
        ang, lin = _joint_axis(jm, model.nq)
        if kind in _PRISMATIC:
            typ, axis = PRISMATIC, lin
        elif kind in _CONTINUOUS:
            typ, axis = CONTINUOUS, ang
        elif kind in _REVOLUTE:
            typ, axis = REVOLUTE, ang
        else:  # pragma: no cover - Robot rejects other joints
            raise ValueError(f"unsupported joint {kind}")
        M = model.jointPlacements[j]
        JT[j - 1, 0] = typ
        JT[j - 1, 1] = model.parents[j]
        JT[j - 1, 2] = jm.idx_q
        JT[j - 1, 3] = jm.idx_v
        JT[j - 1, 4:13] = np.asarray(M.rotation).reshape(9)
        JT[j - 1, 13:16] = M.translation
        JT[j - 1, 16:19] = axis
    FR = np.zeros((2, 13))
    for r, fid in enumerate((frame_base, frame_camera)):
        f = model.frames[fid]
        FR[r, 0] = f.parentJoint
        FR[r, 1:10] = np.asarray(f.placement.rotation).reshape(9)
        FR[r, 10:13] = f.placement.translation
    return JT, FR


# ---------------------------------------------------------------------------------------
# kinematics
# ---------------------------------------------------------------------------------------
@njit
def fk(q, JT, FR, kb):
    """Forward kinematics and the LOCAL_WORLD_ALIGNED Jacobians of the scope frames into kb.

    oMi[j] = oMi[parent] * placement_j * M_j(q): revolute R = c I + s [a]x + (1 - c) a a^T
    (c, s = cos q, sin q; a continuous joint stores (c, s) in q), prismatic p = a q.
    Jacobian column of a revolute joint at point p: [z x (p - o_j); z], prismatic [z; 0]
    (z: the joint axis in world). J_omega: the shaft's (scope_base's) angular rows.
    Returns False (kb untouched) when q has a non-finite entry."""
    nv = JT.shape[0]
    nj = nv + 1
    OM = J_START + 9 * nv
    OZ = OM + 12 * nj
    finite = 0.0
    for i in range(q.shape[0]):
        finite += q[i]
    if not math.isfinite(finite):
        return False
    for a in range(12):
        kb[OM + a] = 0.0
    kb[OM] = 1.0
    kb[OM + 4] = 1.0
    kb[OM + 8] = 1.0
    RJ = np.empty(9)
    RL = np.empty(9)
    for j in range(1, nj):
        r = j - 1
        typ = JT[r, 0]
        par = int(JT[r, 1])
        iq = int(JT[r, 2])
        a0, a1, a2 = JT[r, 16], JT[r, 17], JT[r, 18]
        l0, l1, l2 = JT[r, 13], JT[r, 14], JT[r, 15]
        if typ == PRISMATIC:
            for a in range(9):
                RL[a] = JT[r, 4 + a]
            d0, d1, d2 = a0 * q[iq], a1 * q[iq], a2 * q[iq]
            l0 = l0 + JT[r, 4] * d0 + JT[r, 5] * d1 + JT[r, 6] * d2
            l1 = l1 + JT[r, 7] * d0 + JT[r, 8] * d1 + JT[r, 9] * d2
            l2 = l2 + JT[r, 10] * d0 + JT[r, 11] * d1 + JT[r, 12] * d2
        else:
            if typ == CONTINUOUS:
                c, s = q[iq], q[iq + 1]
            else:
                c, s = math.cos(q[iq]), math.sin(q[iq])
            omc = 1.0 - c
            RJ[0] = c + omc * a0 * a0
            RJ[1] = -s * a2 + omc * a0 * a1
            RJ[2] = s * a1 + omc * a0 * a2
            RJ[3] = s * a2 + omc * a1 * a0
            RJ[4] = c + omc * a1 * a1
            RJ[5] = -s * a0 + omc * a1 * a2
            RJ[6] = -s * a1 + omc * a2 * a0
            RJ[7] = s * a0 + omc * a2 * a1
            RJ[8] = c + omc * a2 * a2
            for a in range(3):
                for b in range(3):
                    RL[3 * a + b] = (
                        JT[r, 4 + 3 * a] * RJ[b]
                        + JT[r, 5 + 3 * a] * RJ[3 + b]
                        + JT[r, 6 + 3 * a] * RJ[6 + b]
                    )
        p9 = OM + 12 * par
        c9 = OM + 12 * j
        for a in range(3):
            r0, r1, r2 = kb[p9 + 3 * a], kb[p9 + 3 * a + 1], kb[p9 + 3 * a + 2]
            kb[c9 + 9 + a] = kb[p9 + 9 + a] + r0 * l0 + r1 * l1 + r2 * l2
            for b in range(3):
                kb[c9 + 3 * a + b] = r0 * RL[b] + r1 * RL[3 + b] + r2 * RL[6 + b]
        for a in range(3):
            kb[OZ + 3 * j + a] = (
                kb[c9 + 3 * a] * a0 + kb[c9 + 3 * a + 1] * a1 + kb[c9 + 3 * a + 2] * a2
            )
    # scope frames: oMf = oMi[parent] * placement
    for f in range(2):
        pj = OM + 12 * int(FR[f, 0])
        op = P_EE if f == 0 else P_CAM
        oR = R_BASE if f == 0 else R_CAM
        for a in range(3):
            s = kb[pj + 9 + a]
            for k in range(3):
                s += kb[pj + 3 * a + k] * FR[f, 10 + k]
            kb[op + a] = s
            for b in range(3):
                s = 0.0
                for k in range(3):
                    s += kb[pj + 3 * a + k] * FR[f, 1 + 3 * k + b]
                kb[oR + 3 * a + b] = s
    # Jacobians
    OJE = J_START
    OJC = J_START + 3 * nv
    OJW = J_START + 6 * nv
    for a in range(9 * nv):
        kb[J_START + a] = 0.0
    for f in range(2):
        j = int(FR[f, 0])
        oJ = OJE if f == 0 else OJC
        opf = P_EE if f == 0 else P_CAM
        while j > 0:
            r = j - 1
            iv = int(JT[r, 3])
            oz = OZ + 3 * j
            oo = OM + 12 * j + 9
            if JT[r, 0] == PRISMATIC:
                for a in range(3):
                    kb[oJ + a * nv + iv] = kb[oz + a]
            else:
                if f == 0:
                    for a in range(3):
                        kb[OJW + a * nv + iv] = kb[oz + a]
                d0 = kb[opf] - kb[oo]
                d1 = kb[opf + 1] - kb[oo + 1]
                d2 = kb[opf + 2] - kb[oo + 2]
                kb[oJ + iv] = kb[oz + 1] * d2 - kb[oz + 2] * d1
                kb[oJ + nv + iv] = kb[oz + 2] * d0 - kb[oz] * d2
                kb[oJ + 2 * nv + iv] = kb[oz] * d1 - kb[oz + 1] * d0
            j = int(JT[r, 1])
    return True


@njit
def rcm_error_norm(kb, lam, p_trocar):
    """||p_trocar - p_rcm||, p_rcm = p_ee + lam (p_cam - p_ee)."""
    s = 0.0
    for a in range(3):
        e = p_trocar[a] - (kb[P_EE + a] + lam * (kb[P_CAM + a] - kb[P_EE + a]))
        s += e * e
    return math.sqrt(s)


@njit
def difference(JT, q0, q1, out):
    """q1 (-) q0 on the tangent space (pinocchio.difference) into out (nv,)."""
    for r in range(JT.shape[0]):
        iq = int(JT[r, 2])
        iv = int(JT[r, 3])
        if JT[r, 0] == CONTINUOUS:
            c0, s0 = q0[iq], q0[iq + 1]
            c1, s1 = q1[iq], q1[iq + 1]
            out[iv] = math.atan2(c0 * s1 - s0 * c1, c0 * c1 + s0 * s1)
        else:
            out[iv] = q1[iq] - q0[iq]


@njit
def integrate(JT, q, v, dt, out):
    """q (+) v dt (pinocchio.integrate of the step v dt) into out (nq,)."""
    for r in range(JT.shape[0]):
        iq = int(JT[r, 2])
        iv = int(JT[r, 3])
        w = v[iv] * dt
        if JT[r, 0] == CONTINUOUS:
            c, s = q[iq], q[iq + 1]
            cw, sw = math.cos(w), math.sin(w)
            c1 = cw * c - sw * s
            s1 = sw * c + cw * s
            f = (3.0 - (c1 * c1 + s1 * s1)) / 2.0
            out[iq] = c1 * f
            out[iq + 1] = s1 * f
        else:
            out[iq] = q[iq] + w


@njit
def jump(JT, q_last, q, step_max, n_ticks, dq):
    """Safety rule 2: (index of the joint furthest beyond its bound or -1, number of joints
    beyond); dq (nv,) receives |q (-) q_last|, the bound is step_max n_ticks."""
    difference(JT, q_last, q, dq)
    worst = -1
    ratio = 0.0
    count = 0
    for i in range(dq.shape[0]):
        dq[i] = abs(dq[i])
        allowed = step_max[i] if n_ticks == 1 else step_max[i] * n_ticks
        if dq[i] > allowed:
            count += 1
            if dq[i] / allowed > ratio:
                ratio = dq[i] / allowed
                worst = i
    return worst, count


@njit
def admit(JT, q_last, q, step_max, n_ticks, dq, kb, lam, p_trocar):
    """`jump` and `rcm_error_norm` of a tick's input in one call: (worst joint or -1,
    joints beyond their bound, RCM error)."""
    worst, count = jump(JT, q_last, q, step_max, n_ticks, dq)
    return worst, count, rcm_error_norm(kb, lam, p_trocar)


# ---------------------------------------------------------------------------------------
# rotations (pinocchio's log3 / Jlog3, with their Taylor and singular branches)
# ---------------------------------------------------------------------------------------
@njit
def _theta_axis(i0, val, Rn, axis):
    i1 = (i0 + 1) % 3
    i2 = (i0 + 2) % 3
    s = math.sqrt(val + EPS + EPS * EPS) * (1.0 if Rn[i2, i1] >= Rn[i1, i2] else -1.0)
    axis[i0] = s / 2.0
    axis[i1] = 1.0 / (2.0 * s) * (Rn[i1, i0] + Rn[i0, i1])
    axis[i2] = 1.0 / (2.0 * s) * (Rn[i2, i0] + Rn[i0, i2])
    w = 1.0 / (2.0 * s) * (Rn[i2, i1] - Rn[i1, i2])
    nrm = math.sqrt(axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2])
    angle = 2.0 * math.atan2(nrm, w)
    for k in range(3):
        axis[k] /= nrm
    return angle


@njit
def log3(R, out):
    """pinocchio::log3 of the 3 x 3 R: the rotation vector into out (3,); returns theta."""
    Rn = np.empty((3, 3))
    c0 = math.sqrt(R[0, 0] ** 2 + R[1, 0] ** 2 + R[2, 0] ** 2)
    c1 = math.sqrt(R[0, 1] ** 2 + R[1, 1] ** 2 + R[2, 1] ** 2)
    for a in range(3):
        Rn[a, 0] = R[a, 0] / c0
        Rn[a, 1] = R[a, 1] / c1
    Rn[0, 2] = Rn[1, 0] * Rn[2, 1] - Rn[2, 0] * Rn[1, 1]
    Rn[1, 2] = Rn[2, 0] * Rn[0, 1] - Rn[0, 0] * Rn[2, 1]
    Rn[2, 2] = Rn[0, 0] * Rn[1, 1] - Rn[1, 0] * Rn[0, 1]
    x0 = Rn[1, 1] * Rn[2, 2] - Rn[2, 1] * Rn[1, 2]
    x1 = Rn[2, 1] * Rn[0, 2] - Rn[0, 1] * Rn[2, 2]
    x2 = Rn[0, 1] * Rn[1, 2] - Rn[1, 1] * Rn[0, 2]
    Rn[0, 0], Rn[1, 0], Rn[2, 0] = x0, x1, x2
    tr = Rn[0, 0] + Rn[1, 1] + Rn[2, 2]
    cos_v = (tr - 1.0) / 2.0
    w0 = 0.5 * (Rn[2, 1] - Rn[1, 2])
    w1 = 0.5 * (Rn[0, 2] - Rn[2, 0])
    w2 = 0.5 * (Rn[1, 0] - Rn[0, 1])
    if cos_v >= -1.0 + PREC2:
        acos_exp = math.sqrt(2.0 * (1.0 - cos_v) + EPS * EPS)
        if tr <= 3.0 - PREC2:
            theta = math.acos(cos_v) if tr >= -1.0 + PREC2 else math.pi - acos_exp
        else:
            theta = acos_exp
        n2 = w0 * w0 + w1 * w1 + w2 * w2
        t = theta / math.sin(theta) if theta >= PREC2 else 1.0 + n2 / 6.0 + n2 * n2 * 3.0 / 40.0
        out[0] = t * w0
        out[1] = t * w1
        out[2] = t * w2
        return theta
    # theta near pi: the axis from the largest diagonal entry
    v0 = 2.0 * Rn[0, 0] - tr + 1.0
    v1 = 2.0 * Rn[1, 1] - tr + 1.0
    v2 = 2.0 * Rn[2, 2] - tr + 1.0
    if v0 >= v1:
        i0 = 0 if v0 >= v2 else 2
    else:
        i0 = 1 if v1 >= v2 else 2
    val = v0 if i0 == 0 else (v1 if i0 == 1 else v2)
    axis = np.empty(3)
    theta = _theta_axis(i0, val, Rn, axis)
    for k in range(3):
        out[k] = theta * axis[k]
    return theta


@njit
def jlog3(theta, w, Jl):
    """pinocchio::Jlog3(theta, log) into Jl (3, 3)."""
    if theta < PREC3:
        alpha = 1.0 / 12.0 + theta * theta / 720.0
        diag = 0.5 * (2.0 - theta * theta / 6.0)
    else:  # (1 - cos(theta) > 0 here: no 0 / 0 at theta = 0 in plain Python)
        st_1mct = math.sin(theta) / (1.0 - math.cos(theta))
        alpha = 1.0 / (theta * theta) - st_1mct / (2.0 * theta)
        diag = 0.5 * (theta * st_1mct)
    for i in range(3):
        for j in range(3):
            Jl[i, j] = alpha * w[i] * w[j]
        Jl[i, i] += diag
    Jl[0, 1] -= 0.5 * w[2]
    Jl[0, 2] += 0.5 * w[1]
    Jl[1, 0] += 0.5 * w[2]
    Jl[1, 2] -= 0.5 * w[0]
    Jl[2, 0] -= 0.5 * w[1]
    Jl[2, 1] += 0.5 * w[0]


@njit
def _E(R_des, kb, E):
    """E = R_des R_cam^T."""
    for a in range(3):
        for b in range(3):
            E[a, b] = (
                R_des[a, 0] * kb[R_CAM + 3 * b]
                + R_des[a, 1] * kb[R_CAM + 3 * b + 1]
                + R_des[a, 2] * kb[R_CAM + 3 * b + 2]
            )


@njit
def orientation_error(kb, R_des, axis_only):
    """The controller's orientation error [rad]: ||log(R_des R_cam^T)||, or (axis_only)
    atan2(||a x a_des||, a . a_des) of the optical axes (`kinematics.rotation`)."""
    if axis_only:
        a0, a1, a2 = kb[R_CAM + 2], kb[R_CAM + 5], kb[R_CAM + 8]
        b0, b1, b2 = R_des[0, 2], R_des[1, 2], R_des[2, 2]
        c0, c1, c2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
        return math.atan2(math.sqrt(c0 * c0 + c1 * c1 + c2 * c2), a0 * b0 + a1 * b1 + a2 * b2)
    E = np.empty((3, 3))
    _E(R_des, kb, E)
    w = np.empty(3)
    log3(E, w)
    return math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])


# ---------------------------------------------------------------------------------------
# task rows: J (m, nv + 1), error e (m,) and v = sat(K e + v_ff) (m,), written at row r0
# ---------------------------------------------------------------------------------------
@njit
def _velocity(e, gain, ff, use_ff, max_speed, v, r0, m, w):
    """v[r0:r0+m] = w sat(gain e + ff, max_speed) (max_speed <= 0: no saturation)."""
    s = 0.0
    for i in range(m):
        x = gain * e[i]
        if use_ff:
            x = x + ff[i]
        v[r0 + i] = x
        s += x * x
    if max_speed > 0.0:
        nrm = math.sqrt(s)
        if nrm > max_speed:
            f = max_speed / nrm
            for i in range(m):
                v[r0 + i] *= f
    if w != 1.0:
        for i in range(m):
            v[r0 + i] *= w


@njit
def task_velocity(e, gain, ff, use_ff, max_speed, v):
    """v = sat(gain e + ff, max_speed) (`Task.velocity`; max_speed <= 0: none)."""
    _velocity(e, gain, ff, use_ff, max_speed, v, 0, e.shape[0], 1.0)


@njit
def task_rows(code, kb, JT, q, lam, P, R_ref, q_ref, v_ff, omega_ff, J, v, r0, w, e):
    """One built-in task's rows at row r0 of (J, v), scaled by w; its unweighted error into
    e (m,). Returns m. See the task classes for the equations."""
    nv = JT.shape[0]
    n = nv + 1
    OJE = J_START
    OJC = J_START + 3 * nv
    OJW = J_START + 6 * nv
    if code == T_RCM:  # e = p_trocar - p_rcm, J = [(1 - lam) J_p_ee + lam J_p_cam, p_cam - p_ee]
        for a in range(3):
            d = kb[P_CAM + a] - kb[P_EE + a]
            e[a] = P[PR_PT0 + a] - (kb[P_EE + a] + lam * d)
            for k in range(nv):
                J[r0 + a, k] = w * ((1.0 - lam) * kb[OJE + a * nv + k] + lam * kb[OJC + a * nv + k])
            J[r0 + a, nv] = w * d
        _velocity(e, P[PR_KRCM], omega_ff, False, P[PR_RCM_MAX], v, r0, 3, w)
        return 3
    if code == T_ORIENT:  # e = log(R_ref R_cam^T), J = Jlog3 [J_omega, 0]
        E = np.empty((3, 3))
        _E(R_ref, kb, E)
        theta = log3(E, e)
        Jl = np.empty((3, 3))
        jlog3(theta, e, Jl)
        for a in range(3):
            for k in range(nv):
                J[r0 + a, k] = w * (
                    Jl[a, 0] * kb[OJW + k]
                    + Jl[a, 1] * kb[OJW + nv + k]
                    + Jl[a, 2] * kb[OJW + 2 * nv + k]
                )
            J[r0 + a, nv] = 0.0
        _velocity(e, P[PR_KORI], omega_ff, P[PR_ORI_FF] != 0.0, P[PR_MAXW], v, r0, 3, w)
        return 3
    if code == T_AXIS:  # e = T^T (a x a_des), J = -T^T [a_des]x [a]x [J_omega, 0]
        a0, a1, a2 = kb[R_CAM + 2], kb[R_CAM + 5], kb[R_CAM + 8]
        b0, b1, b2 = R_ref[0, 2], R_ref[1, 2], R_ref[2, 2]
        c0, c1, c2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
        # [a_des]x [a]x = a a_des^T - (a_des . a) I
        dot = a0 * b0 + a1 * b1 + a2 * b2
        A = np.empty((3, 3))
        av = (a0, a1, a2)
        bv = (b0, b1, b2)
        for i in range(3):
            for j in range(3):
                A[i, j] = av[i] * bv[j] - (dot if i == j else 0.0)
        for r in range(2):
            e[r] = R_ref[0, r] * c0 + R_ref[1, r] * c1 + R_ref[2, r] * c2
            m0 = -(R_ref[0, r] * A[0, 0] + R_ref[1, r] * A[1, 0] + R_ref[2, r] * A[2, 0])
            m1 = -(R_ref[0, r] * A[0, 1] + R_ref[1, r] * A[1, 1] + R_ref[2, r] * A[2, 1])
            m2 = -(R_ref[0, r] * A[0, 2] + R_ref[1, r] * A[1, 2] + R_ref[2, r] * A[2, 2])
            for k in range(nv):
                J[r0 + r, k] = w * (
                    m0 * kb[OJW + k] + m1 * kb[OJW + nv + k] + m2 * kb[OJW + 2 * nv + k]
                )
            J[r0 + r, nv] = 0.0
        _velocity(e, P[PR_KAXIS], omega_ff, P[PR_ORI_FF] != 0.0, P[PR_MAXW], v, r0, 2, w)
        return 2
    if code == T_INSERT:  # e = lambda_ref - lambda, J = [0 .. 0, 1]
        e[0] = P[PR_LREF] - lam
        for k in range(n):
            J[r0, k] = 0.0
        J[r0, nv] = w
        x = P[PR_KINS] * e[0] + P[PR_LFF]
        mx = P[PR_INS_MAX]
        if mx > 0.0 and abs(x) > mx:
            x *= mx / abs(x)
        v[r0] = w * x if w != 1.0 else x
        return 1
    # posture: e = q_ref (-) q, J = [I, 0]
    difference(JT, q, q_ref, e)
    for i in range(nv):
        for k in range(n):
            J[r0 + i, k] = 0.0
        J[r0 + i, i] = w
    _velocity(e, P[PR_KPOST], v_ff, P[PR_POST_FF] != 0.0, P[PR_POST_MAX], v, r0, nv, w)
    return nv


@njit
def build_rows(prog, kb, JT, q, lam, P, R_ref, q_ref, v_ff, omega_ff, J, v, lev):
    """Every built-in task's rows of a level program into (J, v): prog (k, 3) holds
    (level, task code, weighted) per task, in level order; a task of a level with
    several tasks has its rows scaled by its weight (the RCM's P[PR_WRCM], 1 for the
    others), as `tasks.stack` does. lev (levels + 1) receives the row offsets."""
    nv = JT.shape[0]
    e = np.empty(max(nv, 3))
    r = 0
    cur = -1
    for t in range(prog.shape[0]):
        level = prog[t, 0]
        while cur < level:
            cur += 1
            lev[cur] = r
        code = prog[t, 1]
        w = 1.0
        if prog[t, 2] != 0 and code == T_RCM:
            w = P[PR_WRCM]
        r += task_rows(code, kb, JT, q, lam, P, R_ref, q_ref, v_ff, omega_ff, J, v, r, w, e)
    lev[cur + 1] = r
    return r


# ---------------------------------------------------------------------------------------
# limit right-hand sides (the rows G are constant)
# ---------------------------------------------------------------------------------------
@njit
def joint_damper_h(q, bound, sign, q_rows, k, h, r0):
    """h = max(k (bound - sign q[q_rows]), 0) at rows r0.. (JointPositionLimit)."""
    for i in range(bound.shape[0]):
        x = k * (bound[i] - sign[i] * q[q_rows[i]])
        h[r0 + i] = x if x > 0.0 else 0.0


@njit
def insertion_h(lam, lam_min, lam_max, k, h, r0):
    """[max(k (lambda_max - lam), 0), max(k (lam - lambda_min), 0)] at rows r0, r0 + 1."""
    x = k * (lam_max - lam)
    y = k * (lam - lam_min)
    h[r0] = x if x > 0.0 else 0.0
    h[r0 + 1] = y if y > 0.0 else 0.0


@njit
def limit_h(q, lam, bound, sign, q_rows, kj, vmax, lam_min, lam_max, ki, h):
    """The built-in limits' h in the controller's order: joint position dampers (2 m),
    joint and lambda velocity (2 (nv + 1): vmax, then vmax), insertion range (2)."""
    m = bound.shape[0]
    joint_damper_h(q, bound, sign, q_rows, kj, h, 0)
    n = vmax.shape[0]
    for i in range(n):
        h[m + i] = vmax[i]
        h[m + n + i] = vmax[i]
    insertion_h(lam, lam_min, lam_max, ki, h, m + 2 * n)
    return m + 2 * n + 2


@njit
def build_tick(
    prog, kb, JT, q, lam, P, R_ref, q_ref, v_ff, omega_ff, J, v, lev,
    bound, sign, q_rows, kj, vmax, lam_min, lam_max, ki, h,
):  # fmt: skip
    """`build_rows` and `limit_h` in one call (the controller's tick); returns the rows."""
    limit_h(q, lam, bound, sign, q_rows, kj, vmax, lam_min, lam_max, ki, h)
    return build_rows(prog, kb, JT, q, lam, P, R_ref, q_ref, v_ff, omega_ff, J, v, lev)


@njit
def finish(JT, q, xi, dt, q_next, kb, R_goal, axis_only):
    """The tick's command and its orientation diagnostic: q_next = q (+) xi[:nv] dt
    (`integrate`); returns `orientation_error(kb, R_goal, axis_only)`."""
    integrate(JT, q, xi, dt, q_next)
    return orientation_error(kb, R_goal, axis_only)


# ---------------------------------------------------------------------------------------
# the pinv solve
# ---------------------------------------------------------------------------------------
@njit
def _cholesky(M, L, shift):
    """L L^T = M - shift I (lower L); False if a pivot is not positive."""
    m = M.shape[0]
    for j in range(m):
        s = M[j, j] - shift
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not (s > 0.0):
            return False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, m):
            s = M[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / d
    return True


@njit
def _row_gram(A, M):
    """M = A A^T (m, m) for A (m, n); returns its trace."""
    m, n = A.shape
    tr = 0.0
    for i in range(m):
        for j in range(i + 1):
            s = 0.0
            for k in range(n):
                s += A[i, k] * A[j, k]
            M[i, j] = s
            M[j, i] = s
        tr += M[i, i]
    return tr


@njit
def damped_pinv(A, damping, thr, rtol, Ap, VVt, need_V):
    """Damped pseudo-inverse A^# (n, m) into Ap and, when need_V, the projector V V^T
    (n, n) onto A's row space into VVt (`solvers.linalg.damped_pinv`'s rules: one row in
    closed form; else the eigen-decomposition of A A^T, singular values below rank_tol
    max(1, s_max) dropped, mu^2 = damping^2 (1 - (s / threshold)^2) below the threshold).
    The undamped full-rank case is certified without eigenvectors: A A^T - threshold^2 I
    positive definite (its Cholesky factorisation exists) means s_min > threshold, and
    then A^# = A^T (A A^T)^-1 by Cholesky. Returns 1 when the certificate held."""
    m, n = A.shape
    if m == 1:
        s2 = 0.0
        for k in range(n):
            s2 += A[0, k] * A[0, k]
        s_ = math.sqrt(s2)
        if s_ <= rtol:
            for k in range(n):
                Ap[k, 0] = 0.0
            if need_V:
                VVt[:, :] = 0.0
            return 0
        mu2 = damping * damping * (1.0 - (s_ / thr) ** 2) if s_ < thr else 0.0
        for k in range(n):
            Ap[k, 0] = A[0, k] / (s2 + mu2)
        if need_V:
            for i in range(n):
                for k in range(n):
                    VVt[i, k] = (A[0, i] / s_) * (A[0, k] / s_)
        return 0
    M = np.empty((m, m))
    tr = _row_gram(A, M)
    L = np.zeros((m, m))
    if thr * thr > rtol * rtol * max(1.0, tr) and _cholesky(M, L, thr * thr):
        _cholesky(M, L, 0.0)
        # X = M^-1 A (m, n): L Y = A, then L^T X = Y, row by row with the n columns
        # side by side (independent recurrences: each entry's sum in the same order as
        # column by column, so the same numbers, without one column's chain of
        # divisions waiting on the next); A^# = X^T, V V^T = A^T X
        X = np.empty((m, n))
        for i in range(m):
            d = L[i, i]
            for k in range(n):
                s = A[i, k]
                for j in range(i):
                    s -= L[i, j] * X[j, k]
                X[i, k] = s / d
        for i in range(m - 1, -1, -1):
            d = L[i, i]
            for k in range(n):
                s = X[i, k]
                for j in range(i + 1, m):
                    s -= L[j, i] * X[j, k]
                X[i, k] = s / d
        for k in range(n):
            for i in range(m):
                Ap[k, i] = X[i, k]
        if need_V:
            for i in range(n):
                for k in range(i + 1):
                    s = 0.0
                    for r in range(m):
                        s += A[r, i] * X[r, k]
                    VVt[i, k] = s
                    VVt[k, i] = s
        return 1
    w, U = np.linalg.eigh(M)
    AtU = np.zeros((n, m))
    for k in range(n):
        for i in range(m):
            s = 0.0
            for r in range(m):
                s += A[r, k] * U[r, i]
            AtU[k, i] = s
    wmax = max(1.0, w[m - 1])
    inv = np.empty(m)
    scal = np.empty(m)  # 1 / s for the kept directions, 0 for the dropped ones
    if w[0] >= thr * thr and w[0] > rtol * rtol * wmax:
        for i in range(m):
            inv[i] = 1.0 / w[i]
            scal[i] = 1.0 / math.sqrt(w[i])
    else:
        for i in range(m):
            keep = w[i] > rtol * rtol * wmax
            s2 = w[i] if keep else 0.0
            mu2 = damping * damping * max(1.0 - s2 / (thr * thr), 0.0)
            inv[i] = (1.0 if keep else 0.0) / (s2 + mu2 + (0.0 if keep else 1.0))
            scal[i] = 1.0 / math.sqrt(s2) if keep else 0.0
    for k in range(n):
        for j in range(m):
            s = 0.0
            for i in range(m):
                s += AtU[k, i] * inv[i] * U[j, i]
            Ap[k, j] = s
    if need_V:
        for a in range(n):
            for b in range(a + 1):
                s = 0.0
                for i in range(m):
                    s += AtU[a, i] * scal[i] * AtU[b, i] * scal[i]
                VVt[a, b] = s
                VVt[b, a] = s
    return 0


@njit
def level_residuals(J, v, lev, L, n, xi, res):
    """res[k] = ||J_k xi - v_k|| for the L levels stacked in rows lev[k]:lev[k + 1]."""
    for k in range(L):
        s2 = 0.0
        for i in range(lev[k], lev[k + 1]):
            s = -v[i]
            for c in range(n):
                s += J[i, c] * xi[c]
            s2 += s * s
        res[k] = math.sqrt(s2)


@njit
def pinv_solve(J, v, lev, G, h, scale_rows, damping, thr, rtol, tol, xi, res, scales, active):
    """`PinvSolver.solve_problem` on levels J[lev[k]:lev[k+1]], v (same rows) and limits
    G xi <= h.

    xi_k = xi_{k-1} + (J_k N_{k-1})^# (v_k - J_k xi_{k-1}), N_k = N_{k-1} - V_k V_k^T;
    then, if any row in `scale_rows` (indices: the velocity-kind rows, or, in "all" mode,
    every row) is exceeded, the priority-ordered scaling of the contributions (see
    `PinvSolver`). Writes xi (n,), res (levels,) = ||J_k xi - v_k||, scales (levels,) and
    the indices of the active or violated rows (G xi >= h - tol (1 + |h|), G row non-zero)
    into active; returns (number of active rows, flags: F_FAILED for a non-finite xi,
    then set to 0)."""
    n = J.shape[1]
    L = lev.shape[0] - 1
    mG = h.shape[0]
    parts = np.zeros((L, n))
    N = np.zeros((n, n))
    for i in range(n):
        N[i, i] = 1.0
        xi[i] = 0.0
    VVt = np.zeros((n, n))
    for k in range(L):
        r0, r1 = lev[k], lev[k + 1]
        m = r1 - r0
        A = np.empty((m, n))
        rhs = np.empty(m)
        for i in range(m):
            s = v[r0 + i]
            for c in range(n):
                if k == 0:
                    A[i, c] = J[r0 + i, c]
                else:
                    t = 0.0
                    for d in range(n):
                        t += J[r0 + i, d] * N[d, c]
                    A[i, c] = t
                    s -= J[r0 + i, c] * xi[c]
            rhs[i] = s
        Ap = np.empty((n, m))
        need_V = k < L - 1
        damped_pinv(A, damping, thr, rtol, Ap, VVt, need_V)
        for c in range(n):
            s = 0.0
            for i in range(m):
                s += Ap[c, i] * rhs[i]
            parts[k, c] = s
            xi[c] += s
        if need_V:
            for a in range(n):
                for b in range(n):
                    N[a, b] -= VVt[a, b]
        scales[k] = 1.0
    Gx = np.empty(mG)
    for r in range(mG):
        s = 0.0
        for c in range(n):
            s += G[r, c] * xi[c]
        Gx[r] = s
    over = False
    for i in range(scale_rows.shape[0]):
        r = scale_rows[i]
        if Gx[r] > h[r]:
            over = True
            break
    if over:
        x = np.zeros(n)
        ns = scale_rows.shape[0]
        for k in range(L):
            mn = np.inf
            hit = False
            for i in range(ns):
                r = scale_rows[i]
                gd = 0.0
                gx = 0.0
                for c in range(n):
                    gd += G[r, c] * parts[k, c]
                    gx += G[r, c] * x[c]
                room = h[r] - gx
                if room < 0.0:
                    room = 0.0
                if gd > room:
                    hit = True
                    ratio = room / gd
                    if ratio < mn:
                        mn = ratio
            if hit:
                scales[k] = min(max(mn, 0.0), 1.0)
            for c in range(n):
                x[c] = x[c] + scales[k] * parts[k, c]
        for c in range(n):
            xi[c] = x[c]
        for r in range(mG):
            s = 0.0
            for c in range(n):
                s += G[r, c] * xi[c]
            Gx[r] = s
    flags = 0
    tot = 0.0
    for c in range(n):
        tot += xi[c]
    if not math.isfinite(tot):
        for c in range(n):
            xi[c] = 0.0
        for r in range(mG):
            Gx[r] = 0.0
        flags = F_FAILED
    level_residuals(J, v, lev, L, n, xi, res)
    nact = active_rows(G, h, Gx, tol, active)
    return nact, flags


@njit
def active_rows(G, h, Gx, tol, active):
    """Indices of the rows with Gx - h >= -tol (1 + |h|) and a non-zero G row into active;
    returns their number (`limits.active_rows`)."""
    nact = 0
    n = G.shape[1]
    for r in range(h.shape[0]):
        if Gx[r] - h[r] >= -tol * (1.0 + abs(h[r])):
            nz = False
            for c in range(n):
                if G[r, c] != 0.0:
                    nz = True
                    break
            if nz:
                active[nact] = r
                nact += 1
    return nact


@njit
def pinv_tick(
    prog, kb, JT, q, lam, P, R_ref, q_ref, v_ff, omega_ff, J, v, lev,
    bound, sign, q_rows, kj, vmax, lam_min, lam_max, ki,
    G, h, scale_rows, damping, thr, rtol, tol, xi, res, scales, active,
    dt, q_next, R_goal, axis_only,
):  # fmt: skip
    """The controller's pinv tick without extra tasks in one call: `build_tick` (the
    built-in rows and limit h into J, v, lev and h; the other limits' rows are already in
    G, h), `pinv_solve` on J[:rows], `finish`. Returns (active rows, flags, orientation
    error)."""
    m = build_tick(
        prog, kb, JT, q, lam, P, R_ref, q_ref, v_ff, omega_ff, J, v, lev,
        bound, sign, q_rows, kj, vmax, lam_min, lam_max, ki, h,
    )  # fmt: skip
    L = prog[prog.shape[0] - 1, 0] + 1
    nact, flags = pinv_solve(
        J[:m], v[:m], lev[: L + 1], G, h, scale_rows, damping, thr, rtol, tol, xi, res, scales,
        active,
    )  # fmt: skip
    err = finish(JT, q, xi, dt, q_next, kb, R_goal, axis_only)
    return nact, flags, err


# ---------------------------------------------------------------------------------------
# the common tick in two calls: the input's admission, then the pinv tick on packed data
# ---------------------------------------------------------------------------------------
# `admit_tick` codes: A_OK admits the input; any other code sends the caller to the
# checked path (`SafetyMonitor.check_input` and the limits' objects), which decides
A_OK, A_NONFINITE, A_JUMP, A_RCM, A_NEAR = 0, 1, 2, 3, 4
MAX_LEVELS = 4  # levels of a built-in program (res and scales have room for 4)
# the common tick's packed blocks (`pack_fast`): a float block F and an int block I whose
# header holds the sizes and the offsets of F's and I's parts
F_KJ, F_LMIN, F_LMAX, F_KI, F_DAMP, F_THR, F_RTOL, F_TOL, F_DT, F_RCM_STOP = range(10)
F_HEAD = 10
(
    I_MJ, I_NS, I_ROWS, I_NQ, I_BOUND, I_SIGN, I_VMAX, I_STEP, I_PT, I_P, I_KB, I_Q, I_DQ,
    I_MOTION, I_V, I_XI, I_RES, I_SC, I_QROWS, I_SCALE, I_LEV, I_ACT,
) = range(22)  # fmt: skip
I_HEAD = 22


def pack_fast(
    nv, nq, n_geoms, rows, bound, sign, q_rows, kj, vmax, lam_min, lam_max, ki, damping, thr,
    rtol, tol, dt, rcm_stop, step_max, p_trocar, P, scale_rows, n_limit_rows,
):  # fmt: skip
    """(F, I): the blocks of `admit_tick` and `pinv_fast`. F: the constants (the built-in
    limits', the pinv solver's, dt, rcm_stop, the jump bound per joint, p_trocar), the
    task parameters P (a copy of `P`; the caller uses F's view from then on), the
    kinematics buffer, the admitted q, scratch, and the outputs v (rows), xi (nv + 1), res
    and scales (MAX_LEVELS each); I: the offsets, q_rows, the rows the levels are scaled
    to, lev (5) and the active rows (n_limit_rows)."""
    n = nv + 1
    mj = bound.shape[0]
    parts_f = [
        ("bound", mj), ("sign", mj), ("vmax", n), ("step", nv), ("pt", 3), ("P", N_PARAMS),
        ("kb", kin_size(nv)), ("q", nq), ("dq", nv), ("motion", max(n_geoms, 1)),
        ("v", rows), ("xi", n), ("res", MAX_LEVELS), ("sc", MAX_LEVELS),
    ]  # fmt: skip
    off, o = {}, F_HEAD
    for name, size in parts_f:
        off[name] = o
        o += size
    F = np.zeros(o)
    F[:F_HEAD] = [kj, lam_min, lam_max, ki, damping, thr, rtol, tol, dt, rcm_stop]
    for name, val in [("bound", bound), ("sign", sign), ("vmax", vmax), ("step", step_max),
                      ("pt", p_trocar), ("P", P)]:  # fmt: skip
        F[off[name] : off[name] + len(val)] = val
    ns = scale_rows.shape[0]
    o_qrows = I_HEAD
    o_scale = o_qrows + mj
    o_lev = o_scale + ns
    o_act = o_lev + 5
    head = [
        mj, ns, rows, nq, off["bound"], off["sign"], off["vmax"], off["step"], off["pt"],
        off["P"], off["kb"], off["q"], off["dq"], off["motion"], off["v"], off["xi"],
        off["res"], off["sc"], o_qrows, o_scale, o_lev, o_act,
    ]  # fmt: skip
    I = np.zeros(o_act + n_limit_rows, dtype=np.int64)
    I[:I_HEAD] = head
    I[o_qrows:o_scale] = q_rows
    I[o_scale:o_lev] = scale_rows
    return F, I


@njit
def admit_tick(q, lam, n_ticks, F, I, JT, FR, use_coll, Fc, Ic):
    """The safety rules 1, 2 and 4 and the collision broad phase's idle test of a tick's
    input in one call, changing nothing the checked path reads: a non-finite q or lam
    (A_NONFINITE), a jump from the last measurement F[I_Q] (`jump`: A_JUMP), an RCM error
    above rcm_stop (A_RCM), or, with use_coll, a broad phase of the packed checker (Fc,
    Ic: `pack_collision`) that no longer holds or a geometry near enough for the narrow
    phase (`broad_motion`: A_NEAR). On A_OK, F's kinematics buffer holds `fk` at q and
    F[I_Q] a copy of q. Returns (code, the RCM error or 0)."""
    nv = JT.shape[0]
    kb = _fast_kb(F, I, nv)
    if not math.isfinite(lam) or not fk(q, JT, FR, kb):
        return A_NONFINITE, 0.0
    oq = I[I_Q]
    q_last = F[oq : oq + q.shape[0]]
    dq = F[I[I_DQ] : I[I_DQ] + nv]
    worst, _ = jump(JT, q_last, q, F[I[I_STEP] : I[I_STEP] + nv], n_ticks, dq)
    if worst >= 0:
        return A_JUMP, 0.0
    err = rcm_error_norm(kb, lam, F[I[I_PT] : I[I_PT] + 3])
    if err > F[F_RCM_STOP]:
        return A_RCM, err
    if use_coll:
        motion = F[I[I_MOTION] : I[I_MOTION] + Ic[CD_NG]]
        reuse, near = broad_motion(JT, Fc, Ic, q, dq, motion)
        if not reuse or near:
            return A_NEAR, err
    for i in range(q.shape[0]):
        q_last[i] = q[i]
    return A_OK, err


@njit
def _fast_params(F, I, max_w, lam_ref, lam_ff, ori_ff, post_ff):
    """F's task parameters P with the tick's reference scalars written in."""
    oP = I[I_P]
    P = F[oP : oP + N_PARAMS]
    P[PR_MAXW] = max_w
    P[PR_LREF] = lam_ref
    P[PR_LFF] = lam_ff
    P[PR_ORI_FF] = ori_ff
    P[PR_POST_FF] = post_ff
    return P


@njit
def pinv_fast(
    prog, lam, R_ref, q_ref, v_ff, omega_ff, R_goal, axis_only,
    max_w, lam_ref, lam_ff, ori_ff, post_ff, F, I, JT, J, G, h, q_next,
):  # fmt: skip
    """`pinv_tick` on the packed blocks (`pack_fast`; the controller's common tick, after
    `admit_tick`): the reference scalars into F's P, the constants from F and I, the
    outputs into F (v, xi, res, scales) and I (lev, the active rows). Returns (active
    rows, flags, orientation error)."""
    nv = JT.shape[0]
    n = nv + 1
    mj, ns, R = I[I_MJ], I[I_NS], I[I_ROWS]
    P = _fast_params(F, I, max_w, lam_ref, lam_ff, ori_ff, post_ff)
    ob, osg, ovm = I[I_BOUND], I[I_SIGN], I[I_VMAX]
    oxi, ores, osc = I[I_XI], I[I_RES], I[I_SC]
    oq, olev = I[I_Q], I[I_LEV]
    return pinv_tick(
        prog, _fast_kb(F, I, nv), JT, F[oq : oq + I[I_NQ]], lam, P,
        R_ref, q_ref, v_ff, omega_ff, J, F[I[I_V] : I[I_V] + R], I[olev : olev + 5],
        F[ob : ob + mj], F[osg : osg + mj], I[I[I_QROWS] : I[I_QROWS] + mj], F[F_KJ],
        F[ovm : ovm + n], F[F_LMIN], F[F_LMAX], F[F_KI], G, h,
        I[I[I_SCALE] : I[I_SCALE] + ns], F[F_DAMP], F[F_THR], F[F_RTOL], F[F_TOL],
        F[oxi : oxi + n], F[ores : ores + MAX_LEVELS], F[osc : osc + MAX_LEVELS],
        I[I[I_ACT] :], F[F_DT], q_next, R_goal, axis_only,
    )  # fmt: skip


@njit
def pinv_admit_fast(
    q, lam, n_ticks, use_coll, Fc, Ic,
    prog, R_ref, q_ref, v_ff, omega_ff, R_goal, axis_only, max_w, lam_ref, lam_ff, ori_ff,
    post_ff, F, I, JT, FR, J, G, h, q_next,
):  # fmt: skip
    """`admit_tick`, then, on A_OK, `pinv_fast`, in one call: the controller's common pinv
    tick when its references are known before the admission and no collision rows of an
    earlier tick are in G, h. Returns (code, RCM error, active rows, flags, orientation
    error); on a code other than A_OK only `admit_tick`'s writes happened (on A_NEAR,
    `pinv_near_fast` goes on)."""
    code, err = admit_tick(q, lam, n_ticks, F, I, JT, FR, use_coll, Fc, Ic)
    if code != A_OK:
        return code, err, 0, 0, 0.0
    nact, flags, orient_err = pinv_fast(
        prog, lam, R_ref, q_ref, v_ff, omega_ff, R_goal, axis_only, max_w, lam_ref, lam_ff,
        ori_ff, post_ff, F, I, JT, J, G, h, q_next,
    )  # fmt: skip
    return code, err, nact, flags, orient_err


@njit
def pinv_near_fast(
    q, lam, max_candidates, Fc, Ic, near,
    prog, R_ref, q_ref, v_ff, omega_ff, R_goal, axis_only, max_w, lam_ref, lam_ff, ori_ff,
    post_ff, F, I, JT, J, G, h, q_next,
):  # fmt: skip
    """The pinv tick after `pinv_admit_fast` returned A_NEAR (admitted; the broad phase
    does not decide alone), in one call: the collision candidates (`collision_candidates`
    on the packed checker Fc, Ic, near, with its stored broad phase); when no pair is left
    for Coal, the tick is admitted (q into F[I_Q]) and solved (`pinv_fast`). Returns (the
    candidates for Coal, active rows, flags, orientation error); with candidates, only
    `collision_candidates`' writes happened."""
    nv = JT.shape[0]
    kb = _fast_kb(F, I, nv)
    n = collision_candidates(kb, JT, q, max_candidates, True, Fc, Ic, near)
    if n > 0:
        return n, 0, 0, 0.0
    oq = I[I_Q]
    for i in range(q.shape[0]):  # admitted (`admit_tick` copies q on A_OK only)
        F[oq + i] = q[i]
    nact, flags, orient_err = pinv_fast(
        prog, lam, R_ref, q_ref, v_ff, omega_ff, R_goal, axis_only, max_w, lam_ref, lam_ff,
        ori_ff, post_ff, F, I, JT, J, G, h, q_next,
    )  # fmt: skip
    return 0, nact, flags, orient_err


@njit
def build_fast(
    prog, lam, R_ref, q_ref, v_ff, omega_ff, max_w, lam_ref, lam_ff, ori_ff, post_ff,
    F, I, JT, J, h,
):  # fmt: skip
    """`build_tick` on the packed blocks (the controller's common tick for a solver that
    takes the stacked rows, hqp): the built-in rows into J and F's v, the row offsets into
    I's lev, the built-in limits' h into h. Returns the number of rows."""
    nv = JT.shape[0]
    n = nv + 1
    mj = I[I_MJ]
    P = _fast_params(F, I, max_w, lam_ref, lam_ff, ori_ff, post_ff)
    ob, osg, ovm = I[I_BOUND], I[I_SIGN], I[I_VMAX]
    oq, olev = I[I_Q], I[I_LEV]
    return build_tick(
        prog, _fast_kb(F, I, nv), JT, F[oq : oq + I[I_NQ]], lam, P,
        R_ref, q_ref, v_ff, omega_ff, J, F[I[I_V] : I[I_V] + I[I_ROWS]], I[olev : olev + 5],
        F[ob : ob + mj], F[osg : osg + mj], I[I[I_QROWS] : I[I_QROWS] + mj], F[F_KJ],
        F[ovm : ovm + n], F[F_LMIN], F[F_LMAX], F[F_KI], h,
    )  # fmt: skip


# ---------------------------------------------------------------------------------------
# the HQP cascade's closed forms (`HqpSolver`: the ProxQP levels stay in Python)
# ---------------------------------------------------------------------------------------
@njit
def _chol_solve(L, b, x):
    """x = (L L^T)^-1 b."""
    m = L.shape[0]
    for i in range(m):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    for i in range(m - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, m):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]


@njit
def _objective_scale(J):
    """c = 1 / max(1, the largest squared row norm of J)."""
    mx = 1.0
    for i in range(J.shape[0]):
        s = 0.0
        for k in range(J.shape[1]):
            s += J[i, k] * J[i, k]
        if s > mx:
            mx = s
    return 1.0 / mx


@njit
def hqp_level1(J, v, reg, x):
    """Level 1's unconstrained minimiser of c ||J x - v||^2 + reg ||x||^2 (c =
    `_objective_scale`): x = J^T (J J^T + (reg / c) I)^-1 v into x. Returns False when
    J J^T + (reg / c) I has no Cholesky factor or x is not finite."""
    m, n = J.shape
    c = _objective_scale(J)
    M = np.empty((m, m))
    _row_gram(J, M)
    for i in range(m):
        M[i, i] += reg / c
    L = np.zeros((m, m))
    if not _cholesky(M, L, 0.0):
        return False
    w = np.empty(m)
    _chol_solve(L, v, w)
    tot = 0.0
    for k in range(n):
        s = 0.0
        for i in range(m):
            s += J[i, k] * w[i]
        x[k] = s
        tot += s
    return math.isfinite(tot)


@njit
def _householder(M, col, row0, v):
    """Householder vector v (len M.shape[0] - row0) that zeroes M[row0 + 1:, col];
    returns (v^T v, the new diagonal entry); v^T v = 0 when the column is already zero."""
    m = M.shape[0]
    s = 0.0
    for i in range(row0, m):
        s += M[i, col] * M[i, col]
    nrm = math.sqrt(s)
    if nrm == 0.0:
        for i in range(m - row0):
            v[i] = 0.0
        return 0.0, 0.0
    alpha = -nrm if M[row0, col] >= 0.0 else nrm
    for i in range(m - row0):
        v[i] = M[row0 + i, col]
    v[0] -= alpha
    vv = 0.0
    for i in range(m - row0):
        vv += v[i] * v[i]
    return vv, alpha


@njit
def _apply_left(M, row0, c0, v, vv):
    """M[row0:, c0:] = (I - 2 v v^T / vv) M[row0:, c0:]."""
    m, k = M.shape
    for c in range(c0, k):
        s = 0.0
        for i in range(m - row0):
            s += v[i] * M[row0 + i, c]
        f = 2.0 * s / vv
        for i in range(m - row0):
            M[row0 + i, c] -= f * v[i]


@njit
def _qr_full(CT, k, Q, R, v):
    """Householder QR of CT[:, :k] (n, k), k <= n: Q (n, n) orthogonal, R[:k, :k] upper,
    CT[:, :k] = Q[:, :k] R[:k, :k]."""
    n = CT.shape[0]
    for i in range(n):
        for j in range(n):
            Q[i, j] = 1.0 if i == j else 0.0
        for j in range(k):
            R[i, j] = CT[i, j]
    for j in range(k):
        vv, alpha = _householder(R[:, :k], j, j, v)
        if vv == 0.0:
            continue
        _apply_left(R[:, :k], j, j, v, vv)
        R[j, j] = alpha
        for i in range(j + 1, n):
            R[i, j] = 0.0
        # Q = Q (I - 2 v v^T / vv) on Q's columns j..n-1
        for r in range(n):
            s = 0.0
            for i in range(n - j):
                s += Q[r, j + i] * v[i]
            f = 2.0 * s / vv
            for i in range(n - j):
                Q[r, j + i] -= f * v[i]


@njit
def null_basis(B, Z, use_Z, rtol, out):
    """Orthonormal basis of the null space of B within span(Z) (all of R^n without use_Z)
    into out[:, :r]; returns r (`solvers.linalg.null_basis`: the eigen-decomposition of
    (B Z)^T (B Z), directions with eigenvalues up to rtol^2 max(1, the largest) null; when
    B Z has full row rank by a Cholesky certificate, the same null space from a
    Householder QR, without the eigen-decomposition)."""
    m = B.shape[0]
    n = B.shape[1] if not use_Z else Z.shape[0]
    r_in = B.shape[1] if not use_Z else Z.shape[1]
    if r_in == 0:
        return 0
    BZ = np.empty((m, r_in))
    for i in range(m):
        for j in range(r_in):
            if use_Z:
                s = 0.0
                for k in range(B.shape[1]):
                    s += B[i, k] * Z[k, j]
                BZ[i, j] = s
            else:
                BZ[i, j] = B[i, j]
    if 0 < m < r_in:
        # full row rank certified: (B Z) (B Z)^T - tau I positive definite, tau = rtol^2
        # max(1, its trace) >= the rank limit below, so the m non-zero eigenvalues of
        # (B Z)^T (B Z) are above it and the null space is the complement of B Z's rows:
        # the last r_in - m columns of the Householder QR of (B Z)^T
        M = np.empty((m, m))
        tr = _row_gram(BZ, M)
        if _cholesky(M, np.zeros((m, m)), rtol * rtol * max(1.0, tr)):
            CT = np.empty((r_in, m))
            for i in range(r_in):
                for j in range(m):
                    CT[i, j] = BZ[j, i]
            Qf = np.empty((r_in, r_in))
            _qr_full(CT, m, Qf, np.empty((r_in, m)), np.empty(r_in))
            r = r_in - m
            for i in range(n):
                for j in range(r):
                    if use_Z:
                        s = 0.0
                        for k in range(r_in):
                            s += Z[i, k] * Qf[k, m + j]
                        out[i, j] = s
                    else:
                        out[i, j] = Qf[i, m + j]
            return r
    Q = np.empty((r_in, r_in))
    _row_gram(BZ.T, Q)  # (B Z)^T (B Z)
    w, W = np.linalg.eigh(Q)
    lim = rtol * rtol * max(1.0, w[r_in - 1])
    r = 0
    while r < r_in and w[r] <= lim:
        r += 1
    for i in range(n):
        for j in range(r):
            if use_Z:
                s = 0.0
                for k in range(r_in):
                    s += Z[i, k] * W[k, j]
                out[i, j] = s
            else:
                out[i, j] = W[i, j]
    return r


@njit
def narrow_basis(B, Z, r, use_Z, rtol, work):
    """Z[:, :r] <- an orthonormal basis of the null space of B within span(Z[:, :r]) (all
    of R^n without use_Z), the step of the cascade from one level to the next; returns
    the new r (`null_basis` into work, copied back)."""
    r = null_basis(B, Z[:, :r], use_Z, rtol, work)
    for i in range(Z.shape[0]):
        for j in range(r):
            Z[i, j] = work[i, j]
    return r


@njit
def hqp_reduced(J, v, x, Z, reg, H, g, x_free):
    """A reduced level's QP data on x = x* + Z y (`HqpSolver._reduced_level`): H = c (J Z)^T
    (J Z) + reg I and g = -c (J Z)^T (v - J x*) + reg Z^T x* into H (r, r), g (r,), and
    its unconstrained minimiser x* - Z H^-1 g into x_free. Returns False when H has no
    Cholesky factor."""
    m, n = J.shape
    r = Z.shape[1]
    c = _objective_scale(J)
    JZ = np.empty((m, r))
    for i in range(m):
        for j in range(r):
            s = 0.0
            for k in range(n):
                s += J[i, k] * Z[k, j]
            JZ[i, j] = s
    res = np.empty(m)
    for i in range(m):
        s = v[i]
        for k in range(n):
            s -= J[i, k] * x[k]
        res[i] = s
    _row_gram(JZ.T, H)  # (J Z)^T (J Z)
    for a in range(r):
        for b in range(r):
            H[a, b] = c * H[a, b]
        H[a, a] += reg
        s = 0.0
        t = 0.0
        for i in range(m):
            s += JZ[i, a] * res[i]
        for k in range(n):
            t += Z[k, a] * x[k]
        g[a] = -c * s + reg * t
    L = np.zeros((r, r))
    if not _cholesky(H, L, 0.0):
        return False
    y = np.empty(r)
    _chol_solve(L, g, y)
    for k in range(n):
        s = x[k]
        for j in range(r):
            s -= Z[k, j] * y[j]
        x_free[k] = s
    return True


@njit
def _meets(G, h, x):
    """G x <= h (every row)."""
    for r in range(h.shape[0]):
        s = 0.0
        for c in range(G.shape[1]):
            s += G[r, c] * x[c]
        if not (s <= h[r]):
            return False
    return True


@njit
def hqp_free(J, v, lev, G, h, reg, rtol, tol, xi, res, active):
    """The HQP cascade when no limit binds (the common tick): level 1's unconstrained
    minimiser (`hqp_level1`) and each lower level's (`hqp_reduced`, on the null space of
    the levels above, `null_basis`), each checked against G x <= h. If every one meets
    the limits they are the cascade's optima: xi, the residuals and the active rows are
    written and (True, active rows) returned; else (False, 0) and the caller runs the
    constrained cascade."""
    n = J.shape[1]
    L = lev.shape[0] - 1
    x = np.empty(n)
    J0 = J[lev[0] : lev[1]]
    if not hqp_level1(J0, v[lev[0] : lev[1]], reg, x) or not _meets(G, h, x):
        return False, 0
    Z = np.eye(n)
    Zn = np.empty((n, n))
    use_Z = False
    a0, a1 = lev[0], lev[1]
    r = n
    for k in range(1, L):
        r = narrow_basis(J[a0:a1], Z, r, use_Z, rtol, Zn)
        use_Z = True
        a0, a1 = lev[k], lev[k + 1]
        if r == 0:
            continue
        H = np.empty((r, r))
        g = np.empty(r)
        x_free = np.empty(n)
        if not hqp_reduced(J[a0:a1], v[a0:a1], x, Z[:, :r], reg, H, g, x_free):
            return False, 0
        if not _meets(G, h, x_free):
            return False, 0
        tot = 0.0
        for c in range(n):
            tot += x_free[c]
        if not math.isfinite(tot):
            return False, 0
        for c in range(n):
            x[c] = x_free[c]
    for c in range(n):
        xi[c] = x[c]
    level_residuals(J, v, lev, L, n, xi, res)
    Gx = np.empty(h.shape[0])
    for rr in range(h.shape[0]):
        s = 0.0
        for c in range(n):
            s += G[rr, c] * xi[c]
        Gx[rr] = s
    return True, active_rows(G, h, Gx, tol, active)


@njit
def hqp_fast(
    prog, lam, R_ref, q_ref, v_ff, omega_ff, R_goal, axis_only, max_w, lam_ref, lam_ff,
    ori_ff, post_ff, F, I, JT, J, G, h, reg, rtol, tol, q_next,
):  # fmt: skip
    """The hqp common tick after `admit_tick` in one call: `build_fast` (the rows into J
    and F's v, the built-in limits' h into h), `hqp_free` on them (G, h: every limit row)
    into F's xi and res and I's active rows, and, when no limit binds and xi is finite,
    `finish` (q_next). Returns (rows m, code, active rows, orientation error): code 0 done;
    1 a limit binds (the caller runs the constrained cascade on J[:m], F's v[:m], I's
    lev); 2 no limit binds but xi is not finite (the caller's stop)."""
    m = build_fast(
        prog, lam, R_ref, q_ref, v_ff, omega_ff, max_w, lam_ref, lam_ff, ori_ff, post_ff, F,
        I, JT, J, h,
    )  # fmt: skip
    n = JT.shape[0] + 1
    L = prog[prog.shape[0] - 1, 0] + 1
    olev, ov, oxi = I[I_LEV], I[I_V], I[I_XI]
    xi = F[oxi : oxi + n]
    ok, nact = hqp_free(
        J[:m], F[ov : ov + m], I[olev : olev + L + 1], G, h, reg, rtol, tol, xi,
        F[I[I_RES] : I[I_RES] + L], I[I[I_ACT] :],
    )  # fmt: skip
    if not ok:
        return m, 1, 0, 0.0
    finite, err = finish_fast(F, I, JT, xi, q_next, R_goal, axis_only)
    return m, 0 if finite else 2, nact, err


@njit
def finish_fast(F, I, JT, xi, q_next, R_goal, axis_only):
    """`finish` on the packed blocks (the admitted q, dt, the kinematics buffer) when xi
    is finite: (True, orientation error), else (False, 0) and q_next untouched."""
    tot = 0.0
    for c in range(xi.shape[0]):
        tot += xi[c]
    if not math.isfinite(tot):
        return False, 0.0
    n = JT.shape[0] + 1
    oq, okb = I[I_Q], I[I_KB]
    err = finish(
        JT, F[oq : oq + I[I_NQ]], xi, F[F_DT], q_next,
        F[okb : okb + J_START + 9 * (n - 1) + 15 * n], R_goal, axis_only,
    )  # fmt: skip
    return True, err


# ---------------------------------------------------------------------------------------
# collision geometry (the Coal narrow phase itself stays in Python)
# ---------------------------------------------------------------------------------------
@njit
def joint_pose(kb, nv, j, R, p):
    """oMi of joint j (from `fk`'s buffer) into R (3, 3), p (3,)."""
    o = J_START + 9 * nv + 12 * j
    for a in range(3):
        p[a] = kb[o + 9 + a]
        for b in range(3):
            R[a, b] = kb[o + 3 * a + b]


@njit
def geom_poses(kb, nv, geom_joint, placement, rows, out):
    """World poses oMi[joint] * placement of the geometries `rows` into out (len, 12:
    R row-major, p); placement (n_geoms, 12) likewise."""
    for t in range(rows.shape[0]):
        g = rows[t]
        o = J_START + 9 * nv + 12 * geom_joint[g]
        for a in range(3):
            s = kb[o + 9 + a]
            for k in range(3):
                s += kb[o + 3 * a + k] * placement[g, 9 + k]
            out[t, 9 + a] = s
            for b in range(3):
                s = 0.0
                for k in range(3):
                    s += kb[o + 3 * a + k] * placement[g, 3 * k + b]
                out[t, 3 * a + b] = s


@njit
def sphere_lower_bounds(
    kb, nv, geom_joint, center_joint, radii, rows, box_idx, box_R, box_p, box_half,
    rnd_idx, rnd_R, rnd_p, rnd_r, out,
):  # fmt: skip
    """Lower bounds (len(rows), n_obstacles) of the geometries' distances to the obstacles
    from their bounding spheres (`CollisionChecker._lower_bounds`): the exact sphere-box
    distance for boxes (centre c in the box frame: max(|R^T (c - p)| - half, 0)), the
    bounding sphere of a round obstacle otherwise, minus the sphere radius."""
    for t in range(rows.shape[0]):
        g = rows[t]
        o = J_START + 9 * nv + 12 * geom_joint[g]
        c0 = kb[o + 9] + kb[o] * center_joint[g, 0] + kb[o + 1] * center_joint[g, 1]
        c0 += kb[o + 2] * center_joint[g, 2]
        c1 = kb[o + 10] + kb[o + 3] * center_joint[g, 0] + kb[o + 4] * center_joint[g, 1]
        c1 += kb[o + 5] * center_joint[g, 2]
        c2 = kb[o + 11] + kb[o + 6] * center_joint[g, 0] + kb[o + 7] * center_joint[g, 1]
        c2 += kb[o + 8] * center_joint[g, 2]
        for b in range(box_idx.shape[0]):
            s = 0.0
            for j in range(3):
                loc = c0 * box_R[b, 0, j] + c1 * box_R[b, 1, j] + c2 * box_R[b, 2, j]
                x = abs(loc - box_p[b, j]) - box_half[b, j]
                if x > 0.0:
                    s += x * x
            out[t, box_idx[b]] = math.sqrt(s) - radii[g]
        for b in range(rnd_idx.shape[0]):
            s = 0.0
            for j in range(3):
                loc = (
                    (c0 - rnd_p[b, 0]) * rnd_R[b, 0, j]
                    + (c1 - rnd_p[b, 1]) * rnd_R[b, 1, j]
                    + (c2 - rnd_p[b, 2]) * rnd_R[b, 2, j]
                )
                s += loc * loc
            out[t, rnd_idx[b]] = math.sqrt(s) - rnd_r[b] - radii[g]


@njit
def broad_update(lb, d_influence, broad_margin, near, skip_margin, near_margin):
    """The collision broad phase from the lower bounds lb (n_geoms, n_obstacles;
    `sphere_lower_bounds`) into near (the pairs within d_influence + broad_margin),
    skip_margin and near_margin (per geometry, the smallest lb - d_influence of its skipped
    and of its kept pairs, inf if none): `CollisionChecker._broad_phase`'s recompute."""
    lim = d_influence + broad_margin
    for g in range(lb.shape[0]):
        skip = np.inf
        keep = np.inf
        for k in range(lb.shape[1]):
            m = lb[g, k] - d_influence
            near[g, k] = lb[g, k] <= lim
            if near[g, k]:
                if m < keep:
                    keep = m
            elif m < skip:
                skip = m
        skip_margin[g] = skip
        near_margin[g] = keep


# ---------------------------------------------------------------------------------------
# the collision checker's arrays packed into two buffers (`CollisionChecker`): every array
# is a view of a float block Fc or an int block Ic, so a kernel takes the checker as two
# arguments (`collision_candidates`, `admit_tick`, `pinv_admit_fast`)
# ---------------------------------------------------------------------------------------
# float blocks of Fc, in order (the checker's attribute and shape in `CollisionChecker`)
(
    CF_CENTER,  # (ng, 3) bounding-sphere centres in their joint frames
    CF_RADII,  # (ng,)
    CF_BOX_R,  # (nb, 3, 3)
    CF_BOX_P,  # (nb, 3)
    CF_BOX_HALF,  # (nb, 3)
    CF_RND_R,  # (nr, 3, 3)
    CF_RND_P,  # (nr, 3)
    CF_RND_RAD,  # (nr,)
    CF_VERTS,  # (nvert, 3)
    CF_PLACEMENT,  # (ng, 12)
    CF_OBS_R,  # (no, 3, 3)
    CF_OBS_P,  # (no, 3)
    CF_OBS_SUP,  # (no, 4)
    CF_AXIS,  # (ng, no, 4) mutable: each pair's last witness direction and distance
    CF_LEVERS,  # (ng, nv)
    CF_SKIP,  # (ng,) mutable: the broad phase's margins
    CF_NEARM,  # (ng,) mutable
    CF_DQ,  # (nv,) scratch
    CF_MOTION,  # (ng,) mutable
    CF_POSES,  # (ng no, 12) output: the candidates' geometry poses
    CF_QBROAD,  # (nq,) mutable: the configuration of the stored broad phase
    CF_SCALARS,  # (2,): d_influence, broad_margin
) = range(22)
N_CF = 22
# int blocks of Ic, after its header
CI_GEOM_JOINT, CI_BOX_IDX, CI_RND_IDX, CI_VSTART, CI_BOX_OF, CI_CAND = range(6)  # cand (ng no, 2)
N_CI = 6
# Ic's header: the dimensions, then the N_CF + 1 float offsets, then the N_CI + 1 int offsets
CD_NG, CD_NO, CD_NB, CD_NR, CD_NVERT, CD_NV, CD_NQ = range(7)
C_FOFF = 7
C_IOFF = C_FOFF + N_CF + 1
C_HEAD = C_IOFF + N_CI + 1


def pack_collision(
    dims: tuple[int, ...], floats: list[Vec], ints: list[NDArray[np.int64]]
) -> tuple[Vec, NDArray[np.int64], list[Vec], list[NDArray[np.int64]]]:
    """(Fc, Ic, float views, int views): the checker's float arrays (in the CF_ order) and
    int arrays (CI_ order) copied into one float and one int block, with views of the
    same shapes for the checker to keep (every write through a view is a write into the
    block the kernels read)."""
    if len(dims) != C_FOFF or len(floats) != N_CF or len(ints) != N_CI:
        raise ValueError("pack_collision: wrong number of dimensions or blocks")
    for k, a in enumerate(floats + ints):  # copied as they are: no silent conversion
        want = np.float64 if k < N_CF else np.int64
        if a.dtype != want:
            raise ValueError(f"pack_collision: block {k} is {a.dtype}, expected {np.dtype(want)}")
    foff = np.cumsum([0] + [a.size for a in floats])
    Ic = np.zeros(C_HEAD + sum(a.size for a in ints), dtype=np.int64)
    Fc = np.zeros(int(foff[-1]))
    Ic[:C_FOFF] = dims
    Ic[C_FOFF:C_IOFF] = foff
    Ic[C_IOFF:C_HEAD] = C_HEAD + np.cumsum([0] + [a.size for a in ints])
    fviews, iviews = [], []
    for k, a in enumerate(floats):
        v = Fc[foff[k] : foff[k + 1]].reshape(a.shape)
        v[...] = a
        fviews.append(v)
    for k, a in enumerate(ints):
        v = Ic[Ic[C_IOFF + k] : Ic[C_IOFF + k + 1]].reshape(a.shape)
        v[...] = a
        iviews.append(v)
    return Fc, Ic, fviews, iviews


@njit
def _cfb(Fc, Ic, k):
    """Fc's float block k (flat)."""
    return Fc[Ic[C_FOFF + k] : Ic[C_FOFF + k + 1]]


@njit
def _cib(Ic, k):
    """Ic's int block k (flat)."""
    return Ic[Ic[C_IOFF + k] : Ic[C_IOFF + k + 1]]


@njit
def broad_motion(JT, Fc, Ic, q, dq, motion):
    """The collision broad phase's reuse test of a packed checker (`pack_collision`; read
    from its blocks in place, no views but q_broad's: the admission of every tick runs
    it; `CollisionChecker.idle`): motion_g = sum_i levers[g, i] |(q (-) q_broad)_i| into
    motion (dq: q (-) q_broad); returns (every geometry moved less than its skipped
    pairs' margin: the broad phase still holds, some geometry moved at least its kept
    pairs' margin: the narrow phase has work)."""
    ng, nv = Ic[CD_NG], Ic[CD_NV]
    ob = Ic[C_FOFF + CF_QBROAD]
    difference(JT, Fc[ob : ob + Ic[CD_NQ]], q, dq)
    ol, osk, onm = Ic[C_FOFF + CF_LEVERS], Ic[C_FOFF + CF_SKIP], Ic[C_FOFF + CF_NEARM]
    reuse = True
    near = False
    for g in range(ng):
        s = 0.0
        for i in range(nv):
            s += Fc[ol + g * nv + i] * abs(dq[i])
        motion[g] = s
        if not (s < Fc[osk + g]):
            reuse = False
        if s >= Fc[onm + g]:
            near = True
    return reuse, near


@njit
def _sphere_views(Fc, Ic):
    """`sphere_lower_bounds`' arrays of a packed checker: (geom_joint, center_joint, radii,
    box_idx, box_R, box_p, box_half, rnd_idx, rnd_R, rnd_p, rnd_r)."""
    ng, nb, nr = Ic[CD_NG], Ic[CD_NB], Ic[CD_NR]
    return (
        _cib(Ic, CI_GEOM_JOINT), _cfb(Fc, Ic, CF_CENTER).reshape((ng, 3)),
        _cfb(Fc, Ic, CF_RADII), _cib(Ic, CI_BOX_IDX), _cfb(Fc, Ic, CF_BOX_R).reshape((nb, 3, 3)),
        _cfb(Fc, Ic, CF_BOX_P).reshape((nb, 3)), _cfb(Fc, Ic, CF_BOX_HALF).reshape((nb, 3)),
        _cib(Ic, CI_RND_IDX), _cfb(Fc, Ic, CF_RND_R).reshape((nr, 3, 3)),
        _cfb(Fc, Ic, CF_RND_P).reshape((nr, 3)), _cfb(Fc, Ic, CF_RND_RAD),
    )  # fmt: skip


@njit
def collision_candidates(kb, JT, q, max_candidates, reusable, Fc, Ic, near):
    """The pairs `CollisionChecker.distances(state, max_candidates=max_candidates)` hands
    to Coal (q the state's configuration, kb its `fk` buffer; max_candidates < 0: None),
    on the packed checker (Fc, Ic: `pack_collision`; near its (ng, no) bool mask; each
    phase takes views of the blocks it reads):

    1. the broad phase: with `reusable` (a stored broad phase and finite levers) its reuse
       test (`broad_motion`), else, or when the test fails, recomputed
       (`sphere_lower_bounds`, `broad_update`) and stored in place (q_broad, near,
       skip_margin, near_margin; motion zeroed);
    2. the geometries that moved at least their kept pairs' margin;
    3. when no cap is given or more pairs than the cap are kept, the sphere prefilter
       (pairs whose current bounding sphere is within d_influence);
    4. each pair's lower bound (`pair_bound`: a box's face planes, the separation along
       the pair's last witness direction `axis`) dropping pairs beyond d_influence;
    5. beyond the cap, the pairs with the cap's smallest lower bounds (the larger of the
       sphere's and the pair's; ties kept).

    cand[:count] gets the pairs (geometry, obstacle) in row-major order, poses[:count]
    each pair's geometry world pose (`geom_poses`). Returns count."""
    nv = JT.shape[0]
    ng, no = near.shape[0], near.shape[1]
    q_broad, motion, dq = _cfb(Fc, Ic, CF_QBROAD), _cfb(Fc, Ic, CF_MOTION), _cfb(Fc, Ic, CF_DQ)
    skip_margin, near_margin = _cfb(Fc, Ic, CF_SKIP), _cfb(Fc, Ic, CF_NEARM)
    sc = _cfb(Fc, Ic, CF_SCALARS)
    d_influence, broad_margin = sc[0], sc[1]
    reuse = False
    if reusable:
        reuse, _ = broad_motion(JT, Fc, Ic, q, dq, motion)
    if not reuse:
        lb = np.empty((ng, no))
        geom_joint, center_joint, radii, box_idx, box_R, box_p, box_half, rnd_idx, rnd_R, \
            rnd_p, rnd_r = _sphere_views(Fc, Ic)  # fmt: skip
        sphere_lower_bounds(
            kb, nv, geom_joint, center_joint, radii, np.arange(ng), box_idx, box_R, box_p,
            box_half, rnd_idx, rnd_R, rnd_p, rnd_r, lb,
        )  # fmt: skip
        broad_update(lb, d_influence, broad_margin, near, skip_margin, near_margin)
        for i in range(q.shape[0]):
            q_broad[i] = q[i]
        for g in range(ng):
            motion[g] = 0.0
    nrows = 0
    count = 0
    for g in range(ng):
        if motion[g] >= near_margin[g]:
            nrows += 1
            for k in range(no):
                if near[g, k]:
                    count += 1
    if nrows == 0:
        return 0
    rows = np.empty(nrows, dtype=np.int64)
    t = 0
    for g in range(ng):
        if motion[g] >= near_margin[g]:
            rows[t] = g
            t += 1
    sel = np.empty((nrows, no), dtype=np.bool_)  # near[rows]
    for t in range(nrows):
        for k in range(no):
            sel[t, k] = near[rows[t], k]
    key = np.empty((nrows, no))  # the pairs' lower bounds (the cap ranks by them)
    nb = Ic[CD_NB]
    geom_joint = _cib(Ic, CI_GEOM_JOINT)
    box_R = _cfb(Fc, Ic, CF_BOX_R).reshape((nb, 3, 3))
    box_p = _cfb(Fc, Ic, CF_BOX_P).reshape((nb, 3))
    box_half = _cfb(Fc, Ic, CF_BOX_HALF).reshape((nb, 3))
    if max_candidates < 0 or count > max_candidates:  # the sphere prefilter
        _, center_joint, radii, box_idx, _, _, _, rnd_idx, rnd_R, rnd_p, rnd_r = _sphere_views(
            Fc, Ic
        )
        sphere_lower_bounds(
            kb, nv, geom_joint, center_joint, radii, rows, box_idx, box_R, box_p, box_half,
            rnd_idx, rnd_R, rnd_p, rnd_r, key,
        )  # fmt: skip
        for t in range(nrows):
            for k in range(no):
                sel[t, k] = key[t, k] <= d_influence
    else:
        key[:] = -np.inf
    verts = _cfb(Fc, Ic, CF_VERTS).reshape((Ic[CD_NVERT], 3))
    vstart, box_of = _cib(Ic, CI_VSTART), _cib(Ic, CI_BOX_OF)
    obs_R = _cfb(Fc, Ic, CF_OBS_R).reshape((no, 3, 3))
    obs_p = _cfb(Fc, Ic, CF_OBS_P).reshape((no, 3))
    obs_sup = _cfb(Fc, Ic, CF_OBS_SUP).reshape((no, 4))
    axis = _cfb(Fc, Ic, CF_AXIS).reshape((ng, no, 4))
    now = 0
    for t in range(nrows):
        for k in range(no):
            if not sel[t, k]:
                continue
            bound = pair_bound(
                kb, nv, geom_joint, verts, vstart, rows[t], k, box_of, box_R, box_p,
                box_half, obs_R, obs_p, obs_sup, axis, d_influence,
            )  # fmt: skip
            if bound > d_influence:  # Coal's distance (GJK's, >= the true one) is farther
                sel[t, k] = False
                continue
            if bound > key[t, k]:
                key[t, k] = bound
            now += 1
    if max_candidates >= 0 and now > max_candidates:  # the cap: the smallest bounds
        vals = np.empty(now)
        i = 0
        for t in range(nrows):
            for k in range(no):
                if sel[t, k]:
                    vals[i] = key[t, k]
                    i += 1
        cut = np.sort(vals)[max_candidates - 1]
        for t in range(nrows):
            for k in range(no):
                if sel[t, k] and not (key[t, k] <= cut):
                    sel[t, k] = False
    cand = _cib(Ic, CI_CAND).reshape((ng * no, 2))
    n = 0
    for t in range(nrows):
        for k in range(no):
            if sel[t, k]:
                cand[n, 0] = rows[t]
                cand[n, 1] = k
                n += 1
    placement = _cfb(Fc, Ic, CF_PLACEMENT).reshape((ng, 12))
    geom_poses(
        kb, nv, geom_joint, placement, cand[:n, 0], _cfb(Fc, Ic, CF_POSES).reshape((ng * no, 12))
    )
    return n


@njit
def collision_pairs(kb, JT, geom_joint, cand, W, n, d_influence, normals, rows, order, axis):
    """The pairs of Coal's results W[:n] (per candidate `cand[t]`: d, the robot's and the
    obstacle's witness points, Coal's normal) within d_influence that have a row
    (`pair_row`: the unit normal into normals[t], n^T J_p into rows[t, :nv]), their
    candidate indices sorted by distance into order (stable: candidate order among equal
    distances, as `list.sort`). Returns their count. Each separated pair's witness
    direction (p1 - p2) / |p1 - p2| goes into axis[g, k, :3] (`pair_bound`'s next axis),
    every pair's distance into axis[g, k, 3]."""
    keep = np.empty(n, dtype=np.int64)
    m = 0
    for t in range(n):
        d = W[t, 0]
        if d > 1e-9 and math.isfinite(d):
            u0, u1, u2 = W[t, 1] - W[t, 4], W[t, 2] - W[t, 5], W[t, 3] - W[t, 6]
            nn = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
            if math.isfinite(nn) and nn > 1e-12:
                g, k = cand[t, 0], cand[t, 1]
                axis[g, k, 0], axis[g, k, 1], axis[g, k, 2] = u0 / nn, u1 / nn, u2 / nn
        axis[cand[t, 0], cand[t, 1], 3] = d  # (NaN: no shortcut, > d_influence fails)
        if d > d_influence:
            continue
        if pair_row(
            kb, JT, geom_joint[cand[t, 0]], W[t, 1:4], W[t, 4:7], d, W[t, 7:10], normals[t],
            rows[t],
        ):  # fmt: skip
            keep[m] = t
            m += 1
    dist = np.empty(m)
    for i in range(m):
        dist[i] = W[keep[i], 0]
    idx = np.argsort(dist, kind="mergesort")
    for i in range(m):
        order[i] = keep[idx[i]]
    return m


@njit
def collision_limit_rows(W, rows, order, m, k, d_safe, escape, inactive, G, h):
    """`CollisionLimit`'s rows of the m sorted pairs (`collision_pairs`): for the closest
    h.shape[0], G_i = -n^T J_p, h_i = max(k (d - d_safe), -escape); the rest padding (G = 0,
    h = inactive)."""
    for i in range(h.shape[0]):
        for j in range(G.shape[1]):
            G[i, j] = 0.0
        h[i] = inactive
    for i in range(min(m, h.shape[0])):
        t = order[i]
        for j in range(G.shape[1]):
            G[i, j] = -rows[t, j]
        x = k * (W[t, 0] - d_safe)
        h[i] = -escape if -escape > x else x  # Python's max(x, -escape)


@njit
def point_row(kb, JT, joint, p, nrm, out):
    """n^T J_p into out (nv,): J_p the world-aligned Jacobian of the point p fixed to joint
    `joint`'s body (revolute column z x (p - o_j), prismatic z; `fk`'s joint frames)."""
    nv = JT.shape[0]
    OM = J_START + 9 * nv
    OZ = OM + 12 * (nv + 1)
    for i in range(nv):
        out[i] = 0.0
    j = joint
    while j > 0:
        r = j - 1
        iv = int(JT[r, 3])
        z0, z1, z2 = kb[OZ + 3 * j], kb[OZ + 3 * j + 1], kb[OZ + 3 * j + 2]
        if JT[r, 0] == PRISMATIC:
            out[iv] = z0 * nrm[0] + z1 * nrm[1] + z2 * nrm[2]
        else:
            o = OM + 12 * j + 9
            d0, d1, d2 = p[0] - kb[o], p[1] - kb[o + 1], p[2] - kb[o + 2]
            x0 = z1 * d2 - z2 * d1
            x1 = z2 * d0 - z0 * d2
            x2 = z0 * d1 - z1 * d0
            out[iv] = x0 * nrm[0] + x1 * nrm[1] + x2 * nrm[2]
        j = int(JT[r, 1])


# obstacle kinds of `pair_bound`'s support table (obs_sup: kind, then its sizes)
OB_BOX, OB_SPHERE, OB_CAPSULE, OB_CYLINDER = 0.0, 1.0, 2.0, 3.0


@njit
def _axis_bound(kb, o, verts, i0, i1, k, n0, n1, n2, obs_R, obs_p, obs_sup):
    """The separation along the unit axis n (obstacle -> robot) between the vertices
    verts[i0:i1] (joint frame; world pose R, p at kb[o:o + 12]) and obstacle k: min_v n.v -
    the obstacle's support (`pair_bound`), with n.(R v + p) = (R^T n).v + n.p."""
    m0 = n0 * kb[o] + n1 * kb[o + 3] + n2 * kb[o + 6]  # R^T n
    m1 = n0 * kb[o + 1] + n1 * kb[o + 4] + n2 * kb[o + 7]
    m2 = n0 * kb[o + 2] + n1 * kb[o + 5] + n2 * kb[o + 8]
    amin = np.inf
    for i in range(i0, i1):
        x = m0 * verts[i, 0] + m1 * verts[i, 1] + m2 * verts[i, 2]
        if x < amin:
            amin = x
    amin += n0 * kb[o + 9] + n1 * kb[o + 10] + n2 * kb[o + 11]
    sup = n0 * obs_p[k, 0] + n1 * obs_p[k, 1] + n2 * obs_p[k, 2]
    kind = obs_sup[k, 0]
    if kind == OB_BOX:
        for j in range(3):
            c = n0 * obs_R[k, 0, j] + n1 * obs_R[k, 1, j] + n2 * obs_R[k, 2, j]
            sup += obs_sup[k, 1 + j] * abs(c)
    else:
        c = n0 * obs_R[k, 0, 2] + n1 * obs_R[k, 1, 2] + n2 * obs_R[k, 2, 2]
        r = obs_sup[k, 1]
        if kind == OB_SPHERE:
            sup += r
        elif kind == OB_CAPSULE:
            sup += obs_sup[k, 2] * abs(c) + r
        else:  # cylinder
            sup += obs_sup[k, 2] * abs(c) + r * math.sqrt(max(0.0, 1.0 - c * c))
    return amin - sup


@njit
def _face_bound(kb, o, verts, i0, i1, b, box_R, box_p, box_half):
    """The largest over box b's six face planes of the smallest signed distance of the
    vertices verts[i0:i1] to the plane (`pair_bound`): each vertex in the box frame,
    M v + t with M = B^T R, t = B^T p - c (R, p: the joint's world pose; B, c: the box's
    rotation and its centre in the box frame, `box_p`), its extent per box axis."""
    M = np.empty((3, 3))
    t = np.empty(3)
    for j in range(3):
        for col in range(3):
            M[j, col] = (
                box_R[b, 0, j] * kb[o + col]
                + box_R[b, 1, j] * kb[o + 3 + col]
                + box_R[b, 2, j] * kb[o + 6 + col]
            )
        t[j] = (
            box_R[b, 0, j] * kb[o + 9] + box_R[b, 1, j] * kb[o + 10] + box_R[b, 2, j] * kb[o + 11]
            - box_p[b, j]
        )  # fmt: skip
    lo0 = lo1 = lo2 = np.inf
    hi0 = hi1 = hi2 = -np.inf
    for i in range(i0, i1):
        v0, v1, v2 = verts[i, 0], verts[i, 1], verts[i, 2]
        loc = M[0, 0] * v0 + M[0, 1] * v1 + M[0, 2] * v2
        lo0 = min(lo0, loc)
        hi0 = max(hi0, loc)
        loc = M[1, 0] * v0 + M[1, 1] * v1 + M[1, 2] * v2
        lo1 = min(lo1, loc)
        hi1 = max(hi1, loc)
        loc = M[2, 0] * v0 + M[2, 1] * v1 + M[2, 2] * v2
        lo2 = min(lo2, loc)
        hi2 = max(hi2, loc)
    return max(
        lo0 + t[0] - box_half[b, 0], -(hi0 + t[0]) - box_half[b, 0],
        lo1 + t[1] - box_half[b, 1], -(hi1 + t[1]) - box_half[b, 1],
        lo2 + t[2] - box_half[b, 2], -(hi2 + t[2]) - box_half[b, 2],
    )  # fmt: skip


@njit
def pair_bound(
    kb, nv, geom_joint, verts, vstart, g, k, box_of, box_R, box_p, box_half, obs_R, obs_p,
    obs_sup, axis, d_influence,
):  # fmt: skip
    """A lower bound of the distance between geometry g (the hull of its vertices
    verts[vstart[g]:vstart[g + 1]], in its parent joint's frame) and obstacle k, as far as
    it takes to decide whether the pair is beyond d_influence; -inf if none applies:

    - with a finite unit axis n (axis[g, k, :3], obstacle -> robot: the pair's last
      witness direction): the separation along n, min_v n.v - max_x n.x over the obstacle
      (its support: box n.c + sum_j half_j |n.R_j|; sphere n.c + r; capsule
      n.c + L/2 |n.a| + r; cylinder n.c + L/2 |n.a| + r sqrt(1 - (n.a)^2); a the
      obstacle's z axis): for any unit n, |x - y| >= n.(x - y) >= that separation;
    - a box, when that does not exceed d_influence: the largest over its six face planes
      of the smallest signed distance of the vertices to the plane (every point of the
      geometry is at least that far from the box, which lies on the inner side of each
      plane).

    A pair whose last Coal distance (axis[g, k, 3]) was within d_influence gets -inf
    without either (it goes to Coal).
    """
    if axis[g, k, 3] <= d_influence:
        return -np.inf
    o = J_START + 9 * nv + 12 * geom_joint[g]
    i0, i1 = vstart[g], vstart[g + 1]
    best = -np.inf
    n0, n1, n2 = axis[g, k, 0], axis[g, k, 1], axis[g, k, 2]
    if math.isfinite(n0 + n1 + n2):
        best = _axis_bound(kb, o, verts, i0, i1, k, n0, n1, n2, obs_R, obs_p, obs_sup)
        if best > d_influence:
            return best
    b = box_of[k]
    if b >= 0:
        face = _face_bound(kb, o, verts, i0, i1, b, box_R, box_p, box_half)
        if face > best:
            best = face
    return best


@njit
def pair_row(kb, JT, joint, p1, p2, d, coal_normal, normal, row):
    """A distance row of a robot-obstacle pair: the unit normal from the obstacle's witness
    point p2 to the robot's p1 (in contact, d <= 1e-9: Coal's normal reversed) into normal,
    n^T J_p of the robot's witness point into row (`point_row`). Returns False when the
    normal is not finite or has no length (no row)."""
    for a in range(3):
        normal[a] = p1[a] - p2[a] if d > 1e-9 else -coal_normal[a]
    nn = math.sqrt(normal[0] * normal[0] + normal[1] * normal[1] + normal[2] * normal[2])
    if not math.isfinite(nn) or nn < 1e-12:
        return False
    for a in range(3):
        normal[a] /= nn
    point_row(kb, JT, joint, p1, normal, row)
    return True


@njit
def qp1(H, g, C, d):
    """argmin 1/2 H y^2 + g y s.t. C y <= d (one variable, d >= 0; `linalg.qp_1d`)."""
    y = -g[0] / H[0, 0]
    hi = np.inf
    lo = -np.inf
    for i in range(C.shape[0]):
        c = C[i, 0]
        if c > 0.0:
            r = d[i] / c
            if r < hi:
                hi = r
        elif c < 0.0:
            r = d[i] / c
            if r > lo:
                lo = r
    y = min(y, hi)
    return max(y, lo)


@njit
def qp2(H, g, C, d, tol, y):
    """argmin 1/2 y^T H y + g^T y s.t. C y <= d (two variables, H > 0, d >= 0) into y
    (`linalg.qp_2d`: the unconstrained minimiser if feasible, else the best 1-D optimum on
    the lines of the rows it violates, each within the other rows; 0 if none)."""
    h00, h01, h10, h11 = H[0, 0], H[0, 1], H[1, 0], H[1, 1]
    det = h00 * h11 - h01 * h10
    y0 = -(h11 * g[0] - h01 * g[1]) / det
    y1 = -(h00 * g[1] - h10 * g[0]) / det
    m = C.shape[0]
    y[0], y[1] = y0, y1
    if m == 0:
        return
    best = np.inf
    b0 = 0.0
    b1 = 0.0
    found = False
    for i in range(m):
        if not (C[i, 0] * y0 + C[i, 1] * y1 - (1.0 + tol) * d[i] > tol):
            continue
        found = True
        c0, c1 = C[i, 0], C[i, 1]
        n2 = c0 * c0 + c1 * c1
        nrm = math.sqrt(n2)
        p0, p1 = c0 * (d[i] / n2), c1 * (d[i] / n2)
        u0, u1 = -c1 / nrm, c0 / nrm
        a = (u0 * h00 + u1 * h10) * u0 + (u0 * h01 + u1 * h11) * u1
        t = -(((p0 * h00 + p1 * h10) + g[0]) * u0 + ((p0 * h01 + p1 * h11) + g[1]) * u1) / a
        hi = np.inf
        lo = -np.inf
        parallel_ok = True
        for j in range(m):
            slack = d[j] - (C[j, 0] * p0 + C[j, 1] * p1)
            cu = C[j, 0] * u0 + C[j, 1] * u1
            scale = tol * math.sqrt(C[j, 0] * C[j, 0] + C[j, 1] * C[j, 1])
            if cu > scale:
                r = slack / cu
                if r < hi:
                    hi = r
            elif cu < -scale:
                r = slack / cu
                if r > lo:
                    lo = r
            elif not (slack >= -tol * (1.0 + d[j])):
                parallel_ok = False
        s = min(max(t, lo), hi)
        q0, q1 = p0 + s * u0, p1 + s * u1
        f = 0.5 * ((q0 * h00 + q1 * h10) * q0 + (q0 * h01 + q1 * h11) * q1) + q0 * g[0]
        f += q1 * g[1]
        if lo > hi + tol or not parallel_ok:
            f = np.inf
        if f < best:
            best, b0, b1 = f, q0, q1
    if not found:
        return
    if math.isfinite(best):
        y[0], y[1] = b0, b1
    else:
        y[0], y[1] = 0.0, 0.0
