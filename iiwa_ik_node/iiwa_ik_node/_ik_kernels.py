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

from iiwa_common.kinematics import ELBOW_FRAME_INDEX, ELBOW_MOVING_JOINTS, N_JOINTS, frames_kernel

N_POSE_ROWS = 12
N_ROWS = N_POSE_ROWS + 3


@numba.njit(cache=True)
def evaluate(
    q,
    a,
    cos_alpha,
    sin_alpha,
    d,
    T_target,
    elbow_target,
    sqrt_w_position,
    sqrt_w_orientation,
    sqrt_w_elbow,
    frames,
    residual,
    jacobian,
    errors,
):
    """Weighted residual (15,) and model Jacobian (15, 7) at ``q``; returns phi.

    ``errors`` receives (position error [m], rotation error [rad], elbow error [m]).
    """
    frames_kernel(q, a, cos_alpha, sin_alpha, d, frames)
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
    """Delta = (J^T J + damping I)^-1 J^T r over the free joints (the others get 0); False if not PD."""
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
            if free[i] and (
                (q[i] >= q_max[i] and delta[i] > 0.0) or (q[i] <= q_min[i] and delta[i] < 0.0)
            ):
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


MAX_POSITION_M = 1e6  # a target position beyond this is not a pose of this robot's world


@numba.njit(cache=True)
def pose_defect(T):
    """Max |R^T R - I| of a 4x4 pose; +inf if an entry is not finite, det(R) < 0, the bottom row
    is not [0, 0, 0, 1] or a coordinate exceeds MAX_POSITION_M.
    """
    for r in range(4):
        for c in range(4):
            if not math.isfinite(T[r, c]):
                return math.inf
    for c in range(4):
        if T[3, c] != (1.0 if c == 3 else 0.0):
            return math.inf
    for r in range(3):
        if abs(T[r, 3]) > MAX_POSITION_M:
            return math.inf
    defect = 0.0
    for i in range(3):
        for j in range(3):
            s = T[0, i] * T[0, j] + T[1, i] * T[1, j] + T[2, i] * T[2, j]
            defect = max(defect, abs(s - (1.0 if i == j else 0.0)))
    det = (
        T[0, 0] * (T[1, 1] * T[2, 2] - T[1, 2] * T[2, 1])
        - T[0, 1] * (T[1, 0] * T[2, 2] - T[1, 2] * T[2, 0])
        + T[0, 2] * (T[1, 0] * T[2, 1] - T[1, 1] * T[2, 0])
    )
    return defect if det > 0.0 else math.inf


# ----------------------------------------------------------------------------------------------
# Whole local searches. One compiled call per search keeps a warm solve at a few microseconds;
# the Python layer (solvers.py) owns restarts, time budgets, the elbow polish and the results.
# ----------------------------------------------------------------------------------------------
# settings vector (float64), built once per solver by solvers.IKSolver
(
    S_MAX_ITERATIONS,
    S_POSITION_TOLERANCE,
    S_ROTATION_TOLERANCE,
    S_STOP_AT_TOLERANCE,
    S_HAS_ELBOW,
    S_ELBOW_FTOL,
    S_STALL_WINDOW,
    S_STALL_RATIO,
    S_NR_EPSILON,
    S_LM_PHI_MAX,
    S_LM_NU,
    S_LM_LAMBDA0,
    S_LM_LAMBDA_MAX,
    S_BFGS_EPSILON,
    S_BFGS_ALPHA0,
    S_BFGS_BETA,
    S_BFGS_C1,
    S_BFGS_C2,
    S_BFGS_WOLFE,
    S_BFGS_SCALE_H0,
    S_BFGS_GAUSS_NEWTON_H0,
    N_SETTINGS,
) = range(22)

# stop reasons (solvers.Reason lists them in this order)
(
    R_CONVERGED,
    R_METHOD_CRITERION,
    R_MAX_ITERATIONS,
    R_STALLED,
    R_LINE_SEARCH_FAILED,
    R_NON_FINITE,
) = range(6)

GAUSS_NEWTON_REGULARISATION = 1e-6  # mu / trace(J^T W J) for BFGS's H_0: J^T W J has rank 6 of 7
LM_LAMBDA_MIN = 1e-100  # floor of the LM damping: lambda^2 must not underflow to 0
ACTIVE_TOLERANCE = (
    1e-12  # rad: a joint this close to a limit counts as on it (BFGS steps land 1 ulp short)
)
NR_BACKTRACKS = 30  # halvings of an NR step that increases phi while an elbow target is traded


@numba.njit(cache=True)
def _evaluate_into(q, model, T_target, elbow_target, sqrt_w, frames, residual, jacobian, errors):
    return evaluate(
        q,
        model[0],
        model[1],
        model[2],
        model[3],
        T_target,
        elbow_target,
        sqrt_w[0],
        sqrt_w[1],
        sqrt_w[2],
        frames,
        residual,
        jacobian,
        errors,
    )


@numba.njit(cache=True)
def _clip_into(x, q_min, q_max, out):
    for i in range(N_JOINTS):
        out[i] = q_max[i] if x[i] > q_max[i] else (q_min[i] if x[i] < q_min[i] else x[i])


@numba.njit(cache=True)
def _early_stop(iteration, phi, errors, phi_history, settings):
    """Checks before a step: non-finite, within tolerance, stalled. -1 to go on."""
    if not math.isfinite(phi):
        return R_NON_FINITE
    has_elbow = settings[S_HAS_ELBOW] != 0.0
    if _within_tolerance(errors, settings):
        return R_CONVERGED
    phi_history[iteration] = phi
    window = int(settings[S_STALL_WINDOW])
    # stalled: less than the required decrease over the last `window` iterations (a local minimum,
    # often with joints pinned on their limits); a restart is the better use of the time
    if window > 0 and not has_elbow and iteration >= window:
        if phi > settings[S_STALL_RATIO] * phi_history[iteration - window]:
            return R_STALLED
    return -1


@numba.njit(cache=True)
def _within_tolerance(errors, settings):
    """Pose within tolerance and allowed to stop on it (not while an elbow trade-off runs)."""
    return (
        settings[S_STOP_AT_TOLERANCE] != 0.0
        and settings[S_HAS_ELBOW] == 0.0
        and errors[0] < settings[S_POSITION_TOLERANCE]
        and errors[1] < settings[S_ROTATION_TOLERANCE]
    )


@numba.njit(cache=True)
def _accept_step(phi, phi_t, method_done, settings, q, r, J, err, q_t, r_t, J_t, err_t):
    """Make the trial point the current one; the stop reason after the step, or -1 to go on."""
    q[:] = q_t
    r[:] = r_t
    J[:, :] = J_t
    err[:] = err_t
    if method_done:
        return R_METHOD_CRITERION
    if settings[S_HAS_ELBOW] != 0.0 and 0.0 <= phi - phi_t <= settings[S_ELBOW_FTOL] * phi:
        return R_CONVERGED  # the elbow trade-off has settled
    return -1


@numba.njit(cache=True)
def _budget_reason(errors, settings):
    """Stop reason when the iteration budget ran out."""
    return R_CONVERGED if _within_tolerance(errors, settings) else R_MAX_ITERATIONS


@numba.njit(cache=True)
def lm_search(q0, model, T_target, elbow_target, sqrt_w, settings, q_out, errors_out):
    """Levenberg-Marquardt (eq. 3.6-3.10) with the damping rule of eq. 3.9, within the limits.

    ``model`` is the (6, 7) stack a, cos(alpha), sin(alpha), d, q_min, q_max. Writes the last
    iterate to ``q_out`` and its errors to ``errors_out``; returns (iterations, reason, phi).
    """
    q_min, q_max = model[4], model[5]
    frames = np.empty((N_JOINTS + 1, 4, 4))
    q, q_trial = np.empty(N_JOINTS), np.empty(N_JOINTS)
    _clip_into(q0, q_min, q_max, q)  # the seed, clamped into the limits
    r, J, err = np.empty(N_ROWS), np.empty((N_ROWS, N_JOINTS)), np.empty(3)
    r_t, J_t, err_t = np.empty(N_ROWS), np.empty((N_ROWS, N_JOINTS)), np.empty(3)
    max_iterations = int(settings[S_MAX_ITERATIONS])
    phi_history = np.empty(max_iterations + 1)
    nu, lam, lam_max = settings[S_LM_NU], settings[S_LM_LAMBDA0], settings[S_LM_LAMBDA_MAX]
    phi = _evaluate_into(q, model, T_target, elbow_target, sqrt_w, frames, r, J, err)
    iterations, reason = max_iterations, R_MAX_ITERATIONS
    for iteration in range(max_iterations):
        stop = _early_stop(iteration, phi, err, phi_history, settings)
        if stop >= 0:
            iterations, reason = iteration, stop
            break
        # eq. 3.9: lambda / nu if it decreases phi, else lambda, else lambda nu^w (smallest w)
        phi_t = math.inf
        accepted = False
        candidate = max(lam / nu, LM_LAMBDA_MIN)  # then lam, lam nu, lam nu^2, ...
        while candidate <= lam_max:
            if bounded_damped_step(J, r, candidate * candidate, q, q_min, q_max, q_trial):
                phi_t = _evaluate_into(
                    q_trial, model, T_target, elbow_target, sqrt_w, frames, r_t, J_t, err_t
                )
                if phi_t <= phi:
                    accepted = True
                    lam = candidate
                    break
            candidate *= nu
        # eq. 3.9 accepts phi(lambda) <= phi_n; no decrease at all (a minimum of the clamped
        # problem, or a zero step on a limit) ends the search instead of spending the budget
        if not accepted or (phi_t == phi and settings[S_HAS_ELBOW] == 0.0):
            iterations, reason = iteration, R_STALLED
            break
        stop = _accept_step(
            phi,
            phi_t,
            phi_t <= settings[S_LM_PHI_MAX],  # eq. 3.10
            settings,
            q,
            r,
            J,
            err,
            q_trial,
            r_t,
            J_t,
            err_t,
        )
        phi = phi_t
        if stop >= 0:
            iterations, reason = iteration + 1, stop
            break
    else:
        reason = _budget_reason(err, settings)
    q_out[:] = q
    errors_out[:] = err
    return iterations, reason, phi


@numba.njit(cache=True)
def nr_search(q0, model, T_target, elbow_target, sqrt_w, settings, q_out, errors_out):
    """Newton-Raphson: full minimum-norm steps J^+ e (eq. 3.1-3.3), stop rule eq. 3.4.

    The 15x7 Jacobian has rank 6 at most (7 joints, 6-D pose), so ``J^+`` is the SVD
    pseudo-inverse. Joints on a limit whose step points outwards are frozen (their column
    removed) and the step solved again. Same interface as :func:`lm_search`.
    """
    q_min, q_max = model[4], model[5]
    frames = np.empty((N_JOINTS + 1, 4, 4))
    q, q_trial = np.empty(N_JOINTS), np.empty(N_JOINTS)
    _clip_into(q0, q_min, q_max, q)  # the seed, clamped into the limits
    r, J, err = np.empty(N_ROWS), np.empty((N_ROWS, N_JOINTS)), np.empty(3)
    r_t, J_t, err_t = np.empty(N_ROWS), np.empty((N_ROWS, N_JOINTS)), np.empty(3)
    J_free, delta, x = np.empty((N_ROWS, N_JOINTS)), np.empty(N_JOINTS), np.empty(N_JOINTS)
    free = np.empty(N_JOINTS, dtype=np.bool_)
    max_iterations = int(settings[S_MAX_ITERATIONS])
    phi_history = np.empty(max_iterations + 1)
    phi = _evaluate_into(q, model, T_target, elbow_target, sqrt_w, frames, r, J, err)
    iterations, reason = max_iterations, R_MAX_ITERATIONS
    for iteration in range(max_iterations):
        stop = _early_stop(iteration, phi, err, phi_history, settings)
        if stop >= 0:
            iterations, reason = iteration, stop
            break
        free[:] = True
        for _ in range(N_JOINTS):
            for row in range(N_ROWS):
                for i in range(N_JOINTS):
                    J_free[row, i] = J[row, i] if free[i] else 0.0
            delta[:] = np.linalg.lstsq(J_free, r, rcond=1e-12)[0]  # zero columns get 0
            changed = False
            for i in range(N_JOINTS):
                if free[i] and (
                    (q[i] >= q_max[i] and delta[i] > 0.0) or (q[i] <= q_min[i] and delta[i] < 0.0)
                ):
                    free[i] = False
                    changed = True
            if not changed:
                break
        step = 1.0
        for _ in range(NR_BACKTRACKS + 1):
            for i in range(N_JOINTS):
                x[i] = q[i] + step * delta[i]
            _clip_into(x, q_min, q_max, q_trial)
            phi_t = _evaluate_into(
                q_trial, model, T_target, elbow_target, sqrt_w, frames, r_t, J_t, err_t
            )
            # the pose alone has a solution, so full steps; a traded elbow makes the system
            # inconsistent, where a full step can overshoot: halve it until phi decreases
            if settings[S_HAS_ELBOW] == 0.0 or phi_t <= phi:
                break
            step *= 0.5
        # eq. 3.4: |T(q_k) - T(q_k+1)| / |T(q_k)| <= eps over the 12 pose entries (unweighted)
        change = 0.0
        scale = 0.0
        for row in range(N_POSE_ROWS):
            w = sqrt_w[0] if row % 4 == 3 else sqrt_w[1]
            change += ((r[row] - r_t[row]) / w) ** 2
            scale += (T_target[row // 4, row % 4] - r[row] / w) ** 2
        stop = _accept_step(
            phi,
            phi_t,
            math.sqrt(change) <= settings[S_NR_EPSILON] * math.sqrt(scale),
            settings,
            q,
            r,
            J,
            err,
            q_trial,
            r_t,
            J_t,
            err_t,
        )
        phi = phi_t
        if stop >= 0:
            iterations, reason = iteration + 1, stop
            break
    else:
        reason = _budget_reason(err, settings)
    q_out[:] = q
    errors_out[:] = err
    return iterations, reason, phi


@numba.njit(cache=True)
def _bfgs_trial(
    q, p, alpha, model, T_target, elbow_target, sqrt_w, frames, q_t, r_t, J_t, err_t, g_t, last
):
    """Evaluate phi and its gradient at clip(q + alpha p) into the trial buffers."""
    for i in range(N_JOINTS):
        x = q[i] + alpha * p[i]
        q_t[i] = model[5, i] if x > model[5, i] else (model[4, i] if x < model[4, i] else x)
    phi = _evaluate_into(q_t, model, T_target, elbow_target, sqrt_w, frames, r_t, J_t, err_t)
    gradient(J_t, r_t, g_t)
    last[0] = alpha
    last[1] = phi
    return phi


@numba.njit(cache=True)
def _dot(x, y):
    s = 0.0
    for i in range(x.shape[0]):
        s += x[i] * y[i]
    return s


@numba.njit(cache=True)
def _armijo(
    q,
    p,
    phi0,
    slope,
    alpha_max,
    settings,
    model,
    T_target,
    elbow_target,
    sqrt_w,
    frames,
    q_t,
    r_t,
    J_t,
    err_t,
    g_t,
    last,
):
    """Backtracking alpha <- beta alpha until eq. 3.19 holds; the accepted alpha, or -1."""
    alpha = min(settings[S_BFGS_ALPHA0], alpha_max)
    while alpha > 1e-16:
        phi = _bfgs_trial(
            q,
            p,
            alpha,
            model,
            T_target,
            elbow_target,
            sqrt_w,
            frames,
            q_t,
            r_t,
            J_t,
            err_t,
            g_t,
            last,
        )
        if phi <= phi0 + settings[S_BFGS_C1] * alpha * slope:
            return alpha
        alpha *= settings[S_BFGS_BETA]
    return -1.0


@numba.njit(cache=True)
def _wolfe(
    q,
    p,
    phi0,
    slope,
    alpha_max,
    settings,
    model,
    T_target,
    elbow_target,
    sqrt_w,
    frames,
    q_t,
    r_t,
    J_t,
    err_t,
    g_t,
    last,
):
    """Strong Wolfe conditions, eq. 3.19-3.20 (Nocedal and Wright alg. 3.5 and 3.6), alpha <= alpha_max."""
    c1, c2 = settings[S_BFGS_C1], settings[S_BFGS_C2]
    a_prev, phi_prev, dphi_prev = 0.0, phi0, slope
    alpha = min(settings[S_BFGS_ALPHA0], alpha_max)
    a_lo = a_hi = phi_lo = phi_hi = dphi_lo = 0.0
    bracketed = False
    for i in range(20):
        phi = _bfgs_trial(
            q,
            p,
            alpha,
            model,
            T_target,
            elbow_target,
            sqrt_w,
            frames,
            q_t,
            r_t,
            J_t,
            err_t,
            g_t,
            last,
        )
        dphi = _dot(g_t, p)
        if phi > phi0 + c1 * alpha * slope or (i > 0 and phi >= phi_prev):
            a_lo, phi_lo, dphi_lo, a_hi, phi_hi = a_prev, phi_prev, dphi_prev, alpha, phi
            bracketed = True
            break
        if abs(dphi) <= -c2 * slope:
            return alpha
        if dphi >= 0.0:
            a_lo, phi_lo, dphi_lo, a_hi, phi_hi = alpha, phi, dphi, a_prev, phi_prev
            bracketed = True
            break
        if alpha >= alpha_max:  # the minimum along p lies beyond the first joint limit
            return alpha
        a_prev, phi_prev, dphi_prev = alpha, phi, dphi
        alpha = min(2.0 * alpha, alpha_max)
    if not bracketed:
        return a_prev if a_prev > 0.0 else -1.0
    for _ in range(30):  # zoom
        width = a_hi - a_lo
        curvature = 2.0 * (phi_hi - phi_lo - dphi_lo * width)
        alpha = (
            a_lo - dphi_lo * width * width / curvature if curvature > 0.0 else a_lo + 0.5 * width
        )
        lo, hi = min(a_lo, a_hi), max(a_lo, a_hi)
        if not (lo + 0.1 * (hi - lo) <= alpha <= hi - 0.1 * (hi - lo)):
            alpha = 0.5 * (a_lo + a_hi)
        phi = _bfgs_trial(
            q,
            p,
            alpha,
            model,
            T_target,
            elbow_target,
            sqrt_w,
            frames,
            q_t,
            r_t,
            J_t,
            err_t,
            g_t,
            last,
        )
        dphi = _dot(g_t, p)
        if phi > phi0 + c1 * alpha * slope or phi >= phi_lo:
            a_hi, phi_hi = alpha, phi
        else:
            if abs(dphi) <= -c2 * slope:
                return alpha
            if dphi * (a_hi - a_lo) >= 0.0:
                a_hi, phi_hi = a_lo, phi_lo
            a_lo, phi_lo, dphi_lo = alpha, phi, dphi
        if abs(a_hi - a_lo) < 1e-16:
            break
    return a_lo if a_lo > 0.0 and phi_lo < phi0 else -1.0


@numba.njit(cache=True)
def _reset_inverse_hessian(H, J, held, gauss_newton, scale):
    """H_0: the scaled identity (thesis) or (J_f^T J_f + mu I)^-1 on the free joints; held joints
    get an identity block, decoupled from the free ones.
    """
    for i in range(N_JOINTS):
        for j in range(N_JOINTS):
            H[i, j] = (scale if not gauss_newton else 1.0) if i == j else 0.0
    if not gauss_newton:
        return
    n_free = 0
    index = np.empty(N_JOINTS, dtype=np.int64)
    for i in range(N_JOINTS):
        if not held[i]:
            index[n_free] = i
            n_free += 1
    if n_free == 0:
        return
    B = np.empty((n_free, n_free))
    trace = 0.0
    for a in range(n_free):
        for b in range(n_free):
            s = 0.0
            for row in range(N_ROWS):
                s += J[row, index[a]] * J[row, index[b]]
            B[a, b] = s
        trace += B[a, a]
    mu = GAUSS_NEWTON_REGULARISATION * max(trace, 1e-12)
    for a in range(n_free):
        B[a, a] += mu
    B_inv = np.linalg.inv(B)
    for a in range(n_free):
        for b in range(n_free):
            H[index[a], index[b]] = B_inv[a, b]


@numba.njit(cache=True)
def bfgs_search(q0, model, T_target, elbow_target, sqrt_w, settings, q_out, errors_out):
    """Projected BFGS (eq. 3.13-3.18) with Armijo (eq. 3.19) or strong-Wolfe line searches.

    A joint is held when it sits on a limit and the gradient, or the direction, pushes it
    outwards; held joints do not move, the updates see only the free joints, and H restarts
    whenever the held set changes (the inverse Hessian of the full problem says nothing about
    the reduced one). Steps are capped at the first limit. Same interface as :func:`lm_search`.
    """
    q_min, q_max = model[4], model[5]
    frames = np.empty((N_JOINTS + 1, 4, 4))
    q, q_t = np.empty(N_JOINTS), np.empty(N_JOINTS)
    _clip_into(q0, q_min, q_max, q)  # the seed, clamped into the limits
    r, J, err, g = np.empty(N_ROWS), np.empty((N_ROWS, N_JOINTS)), np.empty(3), np.empty(N_JOINTS)
    r_t, J_t, err_t, g_t = (
        np.empty(N_ROWS),
        np.empty((N_ROWS, N_JOINTS)),
        np.empty(3),
        np.empty(N_JOINTS),
    )
    H, p, y = np.empty((N_JOINTS, N_JOINTS)), np.empty(N_JOINTS), np.empty(N_JOINTS)
    held, held_new = np.zeros(N_JOINTS, dtype=np.bool_), np.zeros(N_JOINTS, dtype=np.bool_)
    at_upper, at_lower = np.zeros(N_JOINTS, dtype=np.bool_), np.zeros(N_JOINTS, dtype=np.bool_)
    last = np.empty(2)
    gauss_newton = settings[S_BFGS_GAUSS_NEWTON_H0] != 0.0
    wolfe = settings[S_BFGS_WOLFE] != 0.0
    max_iterations = int(settings[S_MAX_ITERATIONS])
    phi_history = np.empty(max_iterations + 1)
    scale = 1.0
    updates = 0
    phi = _evaluate_into(q, model, T_target, elbow_target, sqrt_w, frames, r, J, err)
    gradient(J, r, g)
    _reset_inverse_hessian(H, J, held, gauss_newton, scale)
    iterations, reason = max_iterations, R_MAX_ITERATIONS
    for iteration in range(max_iterations):
        stop = _early_stop(iteration, phi, err, phi_history, settings)
        if stop >= 0:
            iterations, reason = iteration, stop
            break
        # direction over the free joints
        slope = 0.0
        for attempt in range(2):
            for i in range(N_JOINTS):
                at_upper[i] = q[i] >= q_max[i] - ACTIVE_TOLERANCE
                at_lower[i] = q[i] <= q_min[i] + ACTIVE_TOLERANCE
                held_new[i] = (at_upper[i] and g[i] < 0.0) or (at_lower[i] and g[i] > 0.0)
            for _ in range(N_JOINTS):
                changed = False
                for i in range(N_JOINTS):
                    if held_new[i] != held[i]:
                        changed = True
                    held[i] = held_new[i]
                if changed or attempt == 1:
                    _reset_inverse_hessian(H, J, held, gauss_newton, scale)
                    updates = 0
                outwards = False
                for i in range(N_JOINTS):
                    s = 0.0
                    for j in range(N_JOINTS):
                        if not held[j]:
                            s -= H[i, j] * g[j]
                    p[i] = s
                    if (at_upper[i] and s > 0.0) or (at_lower[i] and s < 0.0):
                        held_new[i] = True
                        outwards = True
                if not outwards:
                    break
            slope = _dot(g, p)
            if slope < 0.0:
                break
        if (
            not slope < 0.0
        ):  # no descent direction: a KKT point (eq. 3.12 on the free joints) or a failure
            projected_gradient_sq = 0.0
            for i in range(N_JOINTS):
                if not held[i]:
                    projected_gradient_sq += g[i] * g[i]
            reached = math.sqrt(projected_gradient_sq) <= settings[S_BFGS_EPSILON]
            iterations, reason = (
                iteration,
                (R_METHOD_CRITERION if reached else R_LINE_SEARCH_FAILED),
            )
            break
        alpha_max = math.inf
        for i in range(N_JOINTS):
            if p[i] > 0.0:
                alpha_max = min(alpha_max, (q_max[i] - q[i]) / p[i])
            elif p[i] < 0.0:
                alpha_max = min(alpha_max, (q_min[i] - q[i]) / p[i])
        if wolfe:
            alpha = _wolfe(
                q,
                p,
                phi,
                slope,
                alpha_max,
                settings,
                model,
                T_target,
                elbow_target,
                sqrt_w,
                frames,
                q_t,
                r_t,
                J_t,
                err_t,
                g_t,
                last,
            )
        else:
            alpha = _armijo(
                q,
                p,
                phi,
                slope,
                alpha_max,
                settings,
                model,
                T_target,
                elbow_target,
                sqrt_w,
                frames,
                q_t,
                r_t,
                J_t,
                err_t,
                g_t,
                last,
            )
        if alpha <= 0.0:
            iterations, reason = iteration, R_LINE_SEARCH_FAILED
            break
        if last[0] != alpha:
            _bfgs_trial(
                q,
                p,
                alpha,
                model,
                T_target,
                elbow_target,
                sqrt_w,
                frames,
                q_t,
                r_t,
                J_t,
                err_t,
                g_t,
                last,
            )
        phi_t = last[1]
        # inverse-Hessian update, eq. 3.15-3.18, on the free joints
        ys = 0.0
        yy = 0.0
        for i in range(N_JOINTS):
            y[i] = 0.0 if held[i] else g_t[i] - g[i]
            ys += y[i] * (q_t[i] - q[i])
            yy += y[i] * y[i]
        if ys > 1e-300:  # the curvature condition (Armijo alone does not guarantee it)
            if updates == 0 and not gauss_newton and settings[S_BFGS_SCALE_H0] != 0.0:
                scale = ys / yy
                _reset_inverse_hessian(H, J, held, gauss_newton, scale)
            rho = 1.0 / ys
            Hy = H @ y
            yHy = _dot(y, Hy)
            for i in range(N_JOINTS):
                si = q_t[i] - q[i]
                for j in range(N_JOINTS):
                    sj = q_t[j] - q[j]
                    # (I - rho s y^T) H (I - rho y s^T) + rho s s^T, expanded
                    H[i, j] += (rho * rho * yHy + rho) * si * sj - rho * (Hy[i] * sj + si * Hy[j])
            updates += 1
        free_gradient_sq = 0.0
        for i in range(N_JOINTS):
            g[i] = g_t[i]
            if not held[i]:
                free_gradient_sq += g[i] * g[i]
        stop = _accept_step(
            phi,
            phi_t,
            math.sqrt(free_gradient_sq) <= settings[S_BFGS_EPSILON],  # eq. 3.12
            settings,
            q,
            r,
            J,
            err,
            q_t,
            r_t,
            J_t,
            err_t,
        )
        phi = phi_t
        if stop >= 0:
            iterations, reason = iteration + 1, stop
            break
    else:
        reason = _budget_reason(err, settings)
    q_out[:] = q
    errors_out[:] = err
    return iterations, reason, phi
