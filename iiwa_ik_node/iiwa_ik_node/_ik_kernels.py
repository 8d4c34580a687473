"""Compiled inner loops of the IK solvers (numba, no Python objects): residual, Jacobian, steps.

Residual convention (thesis eq. 3.2 and 3.5): the 12 entries of the top three rows of
``T_target - T(q)`` (row-major: ``R[r, 0], R[r, 1], R[r, 2], p[r]`` for r = 0, 1, 2), followed by
the 3 entries of ``elbow_target - elbow(q)``. Every row is multiplied by the square root of its
weight, so that ``phi = 1/2 r^T r = 1/2 e^T W e`` and the Gauss-Newton system is
``(J^T J) delta = J^T r`` with ``J = sqrt(W) dT/dq`` (the derivative of the model, not of e).
"""
from __future__ import annotations

import math

import numba
import numpy as np

from .kinematics import ELBOW_FRAME_INDEX, ELBOW_MOVING_JOINTS, N_JOINTS, _frames_kernel

N_POSE_ROWS = 12
N_ROWS = N_POSE_ROWS + 3


@numba.njit(cache=True)
def evaluate(q, a, cos_alpha, sin_alpha, d, T_target, elbow_target, sqrt_w_position,
             sqrt_w_orientation, sqrt_w_elbow, frames, residual, jacobian, errors):
    """Weighted residual (15,) and model Jacobian (15, 7) at ``q``; returns phi.

    ``errors`` receives (position error [m], rotation error [rad], elbow error [m]).
    """
    _frames_kernel(q, a, cos_alpha, sin_alpha, d, frames)
    ee = N_JOINTS
    # pose residual rows and their Jacobian: d R / d q_i = [z_i]x R, d p / d q_i = z_i x (p - o_i)
    for r in range(3):
        for c in range(4):
            row = 4 * r + c
            w = sqrt_w_position if c == 3 else sqrt_w_orientation
            residual[row] = w * (T_target[r, c] - frames[ee, r, c])
    for i in range(N_JOINTS):
        zx, zy, zz = frames[i, 0, 2], frames[i, 1, 2], frames[i, 2, 2]
        for c in range(4):
            if c == 3:
                vx = frames[ee, 0, 3] - frames[i, 0, 3]
                vy = frames[ee, 1, 3] - frames[i, 1, 3]
                vz = frames[ee, 2, 3] - frames[i, 2, 3]
                w = sqrt_w_position
            else:
                vx, vy, vz = frames[ee, 0, c], frames[ee, 1, c], frames[ee, 2, c]
                w = sqrt_w_orientation
            jacobian[c, i] = w * (zy * vz - zz * vy)
            jacobian[4 + c, i] = w * (zz * vx - zx * vz)
            jacobian[8 + c, i] = w * (zx * vy - zy * vx)
    # elbow rows (zero weight when there is no elbow target)
    k = ELBOW_FRAME_INDEX
    elbow_sq = 0.0
    for r in range(3):
        diff = elbow_target[r] - frames[k, r, 3]
        elbow_sq += diff * diff
        residual[N_POSE_ROWS + r] = sqrt_w_elbow * diff
    for i in range(N_JOINTS):
        if i < ELBOW_MOVING_JOINTS:
            zx, zy, zz = frames[i, 0, 2], frames[i, 1, 2], frames[i, 2, 2]
            vx = frames[k, 0, 3] - frames[i, 0, 3]
            vy = frames[k, 1, 3] - frames[i, 1, 3]
            vz = frames[k, 2, 3] - frames[i, 2, 3]
            jacobian[N_POSE_ROWS, i] = sqrt_w_elbow * (zy * vz - zz * vy)
            jacobian[N_POSE_ROWS + 1, i] = sqrt_w_elbow * (zz * vx - zx * vz)
            jacobian[N_POSE_ROWS + 2, i] = sqrt_w_elbow * (zx * vy - zy * vx)
        else:
            for r in range(3):
                jacobian[N_POSE_ROWS + r, i] = 0.0
    phi = 0.0
    for row in range(N_ROWS):
        phi += residual[row] * residual[row]
    # unweighted errors: position distance and geodesic angle of R_target^T R
    dx = frames[ee, 0, 3] - T_target[0, 3]
    dy = frames[ee, 1, 3] - T_target[1, 3]
    dz = frames[ee, 2, 3] - T_target[2, 3]
    errors[0] = math.sqrt(dx * dx + dy * dy + dz * dz)
    trace = 0.0
    for r in range(3):
        for c in range(3):
            trace += T_target[c, r] * frames[ee, c, r]
    # skew part of M = R_target^T R: M[i, j] = sum_c Rt[c, i] R[c, j]
    m21 = m12 = m02 = m20 = m10 = m01 = 0.0
    for c in range(3):
        m21 += T_target[c, 2] * frames[ee, c, 1]
        m12 += T_target[c, 1] * frames[ee, c, 2]
        m02 += T_target[c, 0] * frames[ee, c, 2]
        m20 += T_target[c, 2] * frames[ee, c, 0]
        m10 += T_target[c, 1] * frames[ee, c, 0]
        m01 += T_target[c, 0] * frames[ee, c, 1]
    sin_2 = math.sqrt((m21 - m12) ** 2 + (m02 - m20) ** 2 + (m10 - m01) ** 2)
    errors[1] = math.atan2(sin_2, trace - 1.0)
    errors[2] = math.sqrt(elbow_sq)
    return 0.5 * phi


@numba.njit(cache=True)
def _cholesky_solve(A, b, n, out):
    """Solve A x = b for symmetric positive definite A (n x n, overwritten); False if not PD."""
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= A[j, k] * A[j, k]
        if not s > 0.0:
            return False
        ljj = math.sqrt(s)
        A[j, j] = ljj
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= A[i, k] * A[j, k]
            A[i, j] = s / ljj
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= A[i, k] * out[k]
        out[i] = s / A[i, i]
    for i in range(n - 1, -1, -1):
        s = out[i]
        for k in range(i + 1, n):
            s -= A[k, i] * out[k]
        out[i] = s / A[i, i]
    return True


@numba.njit(cache=True)
def damped_step(jacobian, residual, damping, free, delta):
    """delta = (J^T J + damping I)^-1 J^T r over the free joints (the others get 0); False if not PD."""
    n = N_JOINTS
    A = np.empty((n, n))
    g = np.empty(n)
    for i in range(n):
        s = 0.0
        for row in range(N_ROWS):
            s += jacobian[row, i] * residual[row]
        g[i] = s if free[i] else 0.0
        for j in range(i + 1):
            if free[i] and free[j]:
                s = 0.0
                for row in range(N_ROWS):
                    s += jacobian[row, i] * jacobian[row, j]
            else:
                s = 0.0
            A[i, j] = s
            A[j, i] = s
        A[i, i] += damping if free[i] else 1.0
    return _cholesky_solve(A, g, n, delta)


@numba.njit(cache=True)
def bounded_damped_step(jacobian, residual, damping, q, q_min, q_max, q_new):
    """Damped Gauss-Newton step that respects the joint limits ("clamping" active set).

    Joints that sit on a limit and whose step points outwards are frozen and the step is solved
    again for the others (their least-squares step then compensates); a remaining overshoot is
    clamped. Writes ``q_new`` and returns False if the system is not positive definite.
    """
    n = N_JOINTS
    free = np.ones(n, dtype=np.bool_)
    delta = np.empty(n)
    for _ in range(n):
        if not damped_step(jacobian, residual, damping, free, delta):
            return False
        changed = False
        for i in range(n):
            if free[i] and ((q[i] >= q_max[i] and delta[i] > 0.0) or (q[i] <= q_min[i] and delta[i] < 0.0)):
                free[i] = False
                changed = True
        if not changed:
            break
    for i in range(n):
        x = q[i] + delta[i]
        q_new[i] = q_max[i] if x > q_max[i] else (q_min[i] if x < q_min[i] else x)
    return True


@numba.njit(cache=True)
def gradient(jacobian, residual, out):
    """Gradient of phi = 1/2 |r|^2 with respect to q: -J^T r (r = target - model)."""
    for i in range(N_JOINTS):
        s = 0.0
        for row in range(N_ROWS):
            s -= jacobian[row, i] * residual[row]
        out[i] = s


@numba.njit(cache=True)
def pose_defect(T):
    """max |R^T R - I| of a 4x4 pose, +inf if any entry is not finite or det(R) < 0."""
    for r in range(4):
        for c in range(4):
            if not math.isfinite(T[r, c]):
                return math.inf
    defect = 0.0
    for i in range(3):
        for j in range(3):
            s = T[0, i] * T[0, j] + T[1, i] * T[1, j] + T[2, i] * T[2, j]
            defect = max(defect, abs(s - (1.0 if i == j else 0.0)))
    det = (T[0, 0] * (T[1, 1] * T[2, 2] - T[1, 2] * T[2, 1])
           - T[0, 1] * (T[1, 0] * T[2, 2] - T[1, 2] * T[2, 0])
           + T[0, 2] * (T[1, 0] * T[2, 1] - T[1, 1] * T[2, 0]))
    return defect if det > 0.0 else math.inf
