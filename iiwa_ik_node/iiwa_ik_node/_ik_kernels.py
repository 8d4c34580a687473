"""Compiled inner loops of the IK solvers: residual, Jacobian, steps and whole local searches.

The kernels are numba functions (``cache=True``) on plain float64 arrays; no Python objects.

Notes
-----
Residual convention (thesis eq. 3.2 and 3.5): the 12 entries of the top three rows of
``T_target - T(q)`` (row-major: ``R[r, 0], R[r, 1], R[r, 2], p[r]`` for r = 0, 1, 2), followed by
the 3 entries of ``elbow_target - elbow(q)``. Every row is multiplied by the square root of its
weight, so that ``phi = 1/2 r^T r = 1/2 e^T W e`` and the Gauss-Newton system is
``(J^T J) delta = J^T r`` with ``J = sqrt(W) dT/dq`` (the derivative of the model, not of e).

Joint angles are in the DH convention of :mod:`iiwa_common.kinematics` [rad], poses and the elbow
in the base frame [m]. A ``model`` argument is the (6, 7) stack ``a, cos(alpha), sin(alpha), d,
q_min, q_max`` of a :class:`iiwa_common.kinematics.RobotModel`.

:func:`nr_search`, :func:`lm_search` and :func:`bfgs_search` are one local search each,
generated from one loop (:func:`_make_local_search`) that owns the iteration budget, the stop
rules, the elbow trade-off and the bookkeeping; only the step (:func:`_nr_step`,
:func:`_lm_step`, :func:`_bfgs_step`) differs.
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
    """Evaluate the weighted residual and the model Jacobian at ``q``; return phi.

    Parameters
    ----------
    q : (7,) joint angles [rad].
    a, cos_alpha, sin_alpha, d : (7,) DH parameters of the model.
    T_target : (4, 4) target pose of frame 7, base frame.
    elbow_target : (3,) elbow target [m], base frame (any value with ``sqrt_w_elbow = 0``).
    sqrt_w_position, sqrt_w_orientation, sqrt_w_elbow : square roots of the weights.
    frames : (8, 4, 4) scratch, left holding the frames of ``q``.
    residual : (15,) output, ``r = sqrt(W) (target - model)`` (module notes).
    jacobian : (15, 7) output, ``sqrt(W) d model / dq``.
    errors : (3,) output, unweighted position error [m], rotation error [rad] (geodesic angle of
        ``R_target^T R``) and elbow distance [m].

    Returns
    -------
    float
        ``phi = 1/2 r^T r``.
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
    """Solve ``A x = b`` into ``out`` for symmetric positive definite A (n x n, overwritten).

    Returns False if A is not positive definite.
    """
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
def damped_step(jacobian, residual, damping, free, delta, normal, rhs):
    """Solve the damped Gauss-Newton step over the free joints.

    ``delta = (J^T J + damping I)^-1 J^T r`` on the joints where ``free`` is True; the others
    get 0. ``normal`` (7, 7) and ``rhs`` (7,) are scratch. Returns False if the system is not
    positive definite (``delta`` is then undefined).
    """
    n = N_JOINTS
    for i in range(n):
        s = 0.0
        for row in range(N_ROWS):
            s += jacobian[row, i] * residual[row]
        rhs[i] = s if free[i] else 0.0
        for j in range(i + 1):
            if free[i] and free[j]:
                s = 0.0
                for row in range(N_ROWS):
                    s += jacobian[row, i] * jacobian[row, j]
            else:
                s = 0.0
            normal[i, j] = s
            normal[j, i] = s
        normal[i, i] += damping if free[i] else 1.0
    return _cholesky_solve(normal, rhs, n, delta)


@numba.njit(cache=True)
def gradient(jacobian, residual, out):
    """Write the gradient ``-J^T r`` of ``phi = 1/2 |r|^2`` with respect to q into ``out``.

    ``r`` is target minus model, so the gradient has the opposite sign of ``J^T r``.
    """
    for i in range(N_JOINTS):
        s = 0.0
        for row in range(N_ROWS):
            s -= jacobian[row, i] * residual[row]
        out[i] = s


MAX_POSITION_M = 1e6  # a target position beyond this is not a pose of this robot's world


@numba.njit(cache=True)
def pose_defect(T):
    """Return ``max |R^T R - I|`` of a 4x4 pose, or +inf if it is not a pose of this world.

    +inf if an entry is not finite, ``det(R) <= 0``, the bottom row is not ``[0, 0, 0, 1]`` or a
    coordinate exceeds ``MAX_POSITION_M``.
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
# Whole local searches: one compiled call per search, no Python between its iterations; the
# Python layer (solvers.py) owns restarts, time budgets, the elbow polish and the results.
#
# Tuples carry a search's arrays between its kernels:
# problem = (model, T_target, elbow_target, sqrt_w, frames): what is solved, and FK scratch;
# point = (q, r, J, errors, g): an iterate, its residual, Jacobian, errors and (BFGS) gradient;
# work: one method's buffers and state (_nr_work, _lm_work, _bfgs_work).
# The kernels that take these tuples on the path of every iteration are inlined into the search
# (inline="always"): an array taken from a tuple is reference-counted, which numba mostly drops
# within one function. Kernels on plain arrays stay calls (inlining them costs compile time).
# ----------------------------------------------------------------------------------------------
# method codes: the constant that specialises a generated kernel
M_NR, M_LM, M_BFGS = range(3)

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

# entries of a method's state vector: what it carries from one iteration to the next
W_LM_LAMBDA = 0  # LM's damping lambda (eq. 3.9)
W_BFGS_SCALE = 0  # BFGS's scale of H_0 = scale I
W_BFGS_UPDATES = 1  # BFGS's inverse-Hessian updates since H was last reset

GAUSS_NEWTON_REGULARISATION = 1e-6  # mu / trace(J^T W J) for BFGS's H_0: J^T W J has rank 6 of 7
LM_LAMBDA_MIN = 1e-100  # floor of the LM damping: lambda^2 must not underflow to 0
# rad: a joint this close to a limit counts as on it (BFGS steps land 1 ulp short)
ACTIVE_TOLERANCE = 1e-12
NR_BACKTRACKS = 30  # halvings of an NR step that increases phi while an elbow target is traded


@numba.njit(cache=True)
def _new_points():
    """Allocate the current and the trial point of a search (module notes)."""
    vectors = np.empty((4, N_JOINTS))
    residuals = np.empty((2, N_ROWS))
    jacobians = np.empty((2, N_ROWS, N_JOINTS))
    errors = np.empty((2, 3))
    current = (vectors[0], residuals[0], jacobians[0], errors[0], vectors[1])
    trial = (vectors[2], residuals[1], jacobians[1], errors[1], vectors[3])
    return current, trial


@numba.njit(cache=True, inline="always")
def _evaluate_point(problem, point):
    """Evaluate ``point`` (its residual, Jacobian and errors at its q); return phi."""
    model, sqrt_w = problem[0], problem[3]
    return evaluate(
        point[0],
        model[0],
        model[1],
        model[2],
        model[3],
        problem[1],
        problem[2],
        sqrt_w[0],
        sqrt_w[1],
        sqrt_w[2],
        problem[4],
        point[1],
        point[2],
        point[3],
    )


@numba.njit(cache=True)
def _clip_into(x, q_min, q_max, out):
    """Write ``x`` clamped into ``[q_min, q_max]`` into ``out``."""
    for i in range(N_JOINTS):
        out[i] = q_max[i] if x[i] > q_max[i] else (q_min[i] if x[i] < q_min[i] else x[i])


@numba.njit(cache=True)
def _clipped_step(q, alpha, direction, q_min, q_max, out):
    """Write ``q + alpha direction`` clamped into ``[q_min, q_max]`` into ``out``."""
    for i in range(N_JOINTS):
        x = q[i] + alpha * direction[i]
        out[i] = q_max[i] if x > q_max[i] else (q_min[i] if x < q_min[i] else x)


@numba.njit(cache=True)
def _within_tolerance(errors, settings):
    """Tell whether the pose is within tolerance and the search may stop on it.

    Not while an elbow trade-off runs: the pose is restored by the polish afterwards.
    """
    return (
        settings[S_STOP_AT_TOLERANCE] != 0.0
        and settings[S_HAS_ELBOW] == 0.0
        and errors[0] < settings[S_POSITION_TOLERANCE]
        and errors[1] < settings[S_ROTATION_TOLERANCE]
    )


@numba.njit(cache=True)
def _early_stop(iteration, phi, errors, phi_history, settings):
    """Check before a step for non-finite, within tolerance or stalled; -1 to go on."""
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
def _stop_after_step(phi, phi_t, method_done, settings):
    """Return the stop reason once a step from phi to phi_t was taken, or -1 to go on."""
    if method_done:
        return R_METHOD_CRITERION
    if settings[S_HAS_ELBOW] != 0.0 and 0.0 <= phi - phi_t <= settings[S_ELBOW_FTOL] * phi:
        return R_CONVERGED  # the elbow trade-off has settled
    return -1


@numba.njit(cache=True)
def _freeze_outward(q, q_min, q_max, delta, free):
    """Freeze the free joints on a limit whose step points outwards; True if any was frozen."""
    changed = False
    for i in range(N_JOINTS):
        if free[i] and (
            (q[i] >= q_max[i] and delta[i] > 0.0) or (q[i] <= q_min[i] and delta[i] < 0.0)
        ):
            free[i] = False
            changed = True
    return changed


@numba.njit(cache=True)
def _nr_work():
    """Allocate NR's work: the step, the Jacobian of the free joints and the free joints."""
    return np.empty(N_JOINTS), np.empty((N_ROWS, N_JOINTS)), np.empty(N_JOINTS, dtype=np.bool_)


@numba.njit(cache=True)
def _lm_work(settings):
    """Allocate LM's work: step, ``J^T r``, normal matrix, free joints and state (W_LM_*)."""
    vectors = np.empty((2, N_JOINTS))
    state = np.empty(1)
    state[W_LM_LAMBDA] = settings[S_LM_LAMBDA0]
    normal = np.empty((N_JOINTS, N_JOINTS))
    return vectors[0], vectors[1], normal, np.empty(N_JOINTS, dtype=np.bool_), state


def _make_active_set_step(method):
    """Return the compiled active-set step of NR or LM (``M_NR`` or ``M_LM``).

    ``method`` is a constant of the compiled function: numba prunes the other method's branch
    before typing, so LM does not compile NR's SVD.
    """

    @numba.njit(cache=True, inline="always")
    def active_set_step(J, r, damping, q, q_min, q_max, work):
        """Solve the step into ``work[0]`` with the "clamping" active set of the limits.

        Joints that sit on a limit and whose step points outwards are frozen and the step is
        solved again for the others (their least-squares step then compensates). NR's step is
        the minimum-norm ``J_free^+ r`` (SVD; the 15x7 Jacobian has rank 6 at most; ``damping``
        unused), LM's the damped :func:`damped_step`. Returns False if LM's system is not
        positive definite.
        """
        if method == M_LM:
            delta, rhs, normal, free, _ = work
        else:
            delta, J_free, free = work
        for i in range(N_JOINTS):
            free[i] = True
        for _ in range(N_JOINTS):
            if method == M_LM:
                if not damped_step(J, r, damping, free, delta, normal, rhs):
                    return False
            else:
                for row in range(N_ROWS):
                    for i in range(N_JOINTS):
                        J_free[row, i] = J[row, i] if free[i] else 0.0
                delta[:] = np.linalg.lstsq(J_free, r, rcond=1e-12)[0]  # zero columns get 0
            if not _freeze_outward(q, q_min, q_max, delta, free):
                break
        return True

    return active_set_step


_nr_active_set_step = _make_active_set_step(M_NR)
_lm_active_set_step = _make_active_set_step(M_LM)


@numba.njit(cache=True, inline="always")
def _nr_step(settings, problem, current, phi, trial, work):
    """Newton-Raphson: the full minimum-norm step ``J^+ e`` (eq. 3.1-3.3), stop rule eq. 3.4.

    Evaluates the trial point into ``trial``; returns ``(phi_t, method_done, stop)`` with stop
    -1 (take the step), as every step function.
    """
    model, T_target, sqrt_w = problem[0], problem[1], problem[3]
    q, r, J = current[0], current[1], current[2]
    q_t, r_t = trial[0], trial[1]
    q_min, q_max = model[4], model[5]
    delta = work[0]
    _nr_active_set_step(J, r, 0.0, q, q_min, q_max, work)
    step = 1.0
    phi_t = math.inf
    for _ in range(NR_BACKTRACKS + 1):
        _clipped_step(q, step, delta, q_min, q_max, q_t)
        phi_t = _evaluate_point(problem, trial)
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
    return phi_t, math.sqrt(change) <= settings[S_NR_EPSILON] * math.sqrt(scale), -1


@numba.njit(cache=True, inline="always")
def _lm_step(settings, problem, current, phi, trial, work):
    """Levenberg-Marquardt (eq. 3.6-3.8) with the damping rule of eq. 3.9, stop rule eq. 3.10.

    Tries ``lambda / nu``, then ``lambda``, then ``lambda nu^w`` and takes the first damping that
    does not increase phi (limits: :func:`_make_active_set_step`, overshoots clamped). Ends the
    search as stalled when none does, or (without an elbow target) when phi does not decrease at
    all: a minimum of the clamped problem, or a zero step on a limit.
    """
    # the candidates' loop takes no array from a tuple: each would be reference-counted there
    model, T_target, elbow_target, sqrt_w, frames = problem
    a, cos_alpha, sin_alpha, d = model[0], model[1], model[2], model[3]
    q_min, q_max = model[4], model[5]
    w_position, w_orientation, w_elbow = sqrt_w[0], sqrt_w[1], sqrt_w[2]
    q, r, J = current[0], current[1], current[2]
    q_t, r_t, J_t, errors_t = trial[0], trial[1], trial[2], trial[3]
    delta, state = work[0], work[4]
    nu, lam_max = settings[S_LM_NU], settings[S_LM_LAMBDA_MAX]
    candidate = max(state[W_LM_LAMBDA] / nu, LM_LAMBDA_MIN)  # then lambda, lambda nu, ...
    while candidate <= lam_max:
        if _lm_active_set_step(J, r, candidate * candidate, q, q_min, q_max, work):
            _clipped_step(q, 1.0, delta, q_min, q_max, q_t)
            phi_t = evaluate(
                q_t,
                a,
                cos_alpha,
                sin_alpha,
                d,
                T_target,
                elbow_target,
                w_position,
                w_orientation,
                w_elbow,
                frames,
                r_t,
                J_t,
                errors_t,
            )
            if phi_t <= phi:
                state[W_LM_LAMBDA] = candidate
                if phi_t == phi and settings[S_HAS_ELBOW] == 0.0:
                    return phi_t, False, R_STALLED
                return phi_t, phi_t <= settings[S_LM_PHI_MAX], -1
        candidate *= nu
    return math.inf, False, R_STALLED


@numba.njit(cache=True, inline="always")
def _bfgs_trial(q, p, alpha, problem, trial, last):
    """Evaluate phi and its gradient at ``clip(q + alpha p)`` into ``trial``; return phi.

    ``last`` receives ``(alpha, phi)``.
    """
    model = problem[0]
    _clipped_step(q, alpha, p, model[4], model[5], trial[0])
    phi = _evaluate_point(problem, trial)
    gradient(trial[2], trial[1], trial[4])
    last[0] = alpha
    last[1] = phi
    return phi


@numba.njit(cache=True)
def _dot(x, y):
    """Return the dot product of two vectors."""
    s = 0.0
    for i in range(x.shape[0]):
        s += x[i] * y[i]
    return s


@numba.njit(cache=True, inline="always")
def _armijo(q, p, phi0, slope, alpha_max, settings, problem, trial, last):
    """Backtrack ``alpha <- beta alpha`` until eq. 3.19 holds; return alpha, or -1.

    Starts at ``min(alpha0, alpha_max)``; ``trial`` and ``last`` as in :func:`_bfgs_trial`.
    """
    alpha = min(settings[S_BFGS_ALPHA0], alpha_max)
    while alpha > 1e-16:
        phi = _bfgs_trial(q, p, alpha, problem, trial, last)
        if phi <= phi0 + settings[S_BFGS_C1] * alpha * slope:
            return alpha
        alpha *= settings[S_BFGS_BETA]
    return -1.0


@numba.njit(cache=True, inline="always")
def _wolfe(q, p, phi0, slope, alpha_max, settings, problem, trial, last):
    """Find alpha <= alpha_max meeting the strong Wolfe conditions (eq. 3.19-3.20); -1 if none.

    Nocedal and Wright, algorithms 3.5 (bracketing) and 3.6 (zoom, quadratic interpolation
    safeguarded to the middle 80 % of the bracket). Returns ``alpha_max`` when phi still
    decreases there (the minimum along ``p`` lies beyond the first joint limit). ``trial`` and
    ``last`` as in :func:`_bfgs_trial`.
    """
    c1, c2 = settings[S_BFGS_C1], settings[S_BFGS_C2]
    g_t = trial[4]
    a_prev, phi_prev, dphi_prev = 0.0, phi0, slope
    alpha = min(settings[S_BFGS_ALPHA0], alpha_max)
    a_lo = a_hi = phi_lo = phi_hi = dphi_lo = 0.0
    bracketed = False
    for i in range(20):
        phi = _bfgs_trial(q, p, alpha, problem, trial, last)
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
        phi = _bfgs_trial(q, p, alpha, problem, trial, last)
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
    """Set H to H_0: ``scale I`` (the thesis) or ``(J_f^T J_f + mu I)^-1`` on the free joints.

    With ``gauss_newton`` the held joints get an identity block, decoupled from the free ones.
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
def _bfgs_work(settings, current):
    """Allocate BFGS's work at the seed (gradient of ``current``, no joint held, H = H_0).

    The work is the direction p, the gradient change y, H, the joint flags (held, held_new,
    at_upper, at_lower), the state (W_BFGS_*) and the last line-search trial (alpha, phi).
    """
    r, J, g = current[1], current[2], current[4]
    vectors = np.empty((2, N_JOINTS))
    H = np.empty((N_JOINTS, N_JOINTS))
    joint_flags = np.zeros((4, N_JOINTS), dtype=np.bool_)
    state = np.empty(2)
    state[W_BFGS_SCALE] = 1.0
    state[W_BFGS_UPDATES] = 0.0
    gradient(J, r, g)
    _reset_inverse_hessian(H, J, joint_flags[0], settings[S_BFGS_GAUSS_NEWTON_H0] != 0.0, 1.0)
    return vectors[0], vectors[1], H, joint_flags, state, np.zeros(2)


@numba.njit(cache=True, inline="always")
def _bfgs_step(settings, problem, current, phi, trial, work):
    """Projected BFGS (eq. 3.13-3.18) with Armijo (eq. 3.19) or strong-Wolfe line searches.

    A joint is held when it sits on a limit and the gradient, or the direction, pushes it
    outwards; held joints do not move, the updates see only the free joints, and H restarts
    whenever the held set changes (the inverse Hessian of the full problem says nothing about
    the reduced one). Steps are capped at the first limit. Stop rule eq. 3.12 on the free
    joints; no descent direction ends the search (method criterion at a KKT point, else a
    failed line search), and so does a failed line search.
    """
    model = problem[0]
    q_min, q_max = model[4], model[5]
    q, J, g = current[0], current[2], current[4]
    q_t, g_t = trial[0], trial[4]
    p, y, H, joint_flags, state, last = work
    held, held_new, at_upper, at_lower = (
        joint_flags[0],
        joint_flags[1],
        joint_flags[2],
        joint_flags[3],
    )
    gauss_newton = settings[S_BFGS_GAUSS_NEWTON_H0] != 0.0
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
                _reset_inverse_hessian(H, J, held, gauss_newton, state[W_BFGS_SCALE])
                state[W_BFGS_UPDATES] = 0.0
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
    if not slope < 0.0:  # no descent direction: a KKT point (eq. 3.12 on the free joints) or not
        projected_gradient_sq = 0.0
        for i in range(N_JOINTS):
            if not held[i]:
                projected_gradient_sq += g[i] * g[i]
        reached = math.sqrt(projected_gradient_sq) <= settings[S_BFGS_EPSILON]
        return phi, False, (R_METHOD_CRITERION if reached else R_LINE_SEARCH_FAILED)
    alpha_max = math.inf
    for i in range(N_JOINTS):
        if p[i] > 0.0:
            alpha_max = min(alpha_max, (q_max[i] - q[i]) / p[i])
        elif p[i] < 0.0:
            alpha_max = min(alpha_max, (q_min[i] - q[i]) / p[i])
    if settings[S_BFGS_WOLFE] != 0.0:
        alpha = _wolfe(q, p, phi, slope, alpha_max, settings, problem, trial, last)
    else:
        alpha = _armijo(q, p, phi, slope, alpha_max, settings, problem, trial, last)
    if alpha <= 0.0:
        return phi, False, R_LINE_SEARCH_FAILED
    if last[0] != alpha:
        _bfgs_trial(q, p, alpha, problem, trial, last)
    phi_t = last[1]
    # inverse-Hessian update, eq. 3.15-3.18, on the free joints
    ys = 0.0
    yy = 0.0
    for i in range(N_JOINTS):
        y[i] = 0.0 if held[i] else g_t[i] - g[i]
        ys += y[i] * (q_t[i] - q[i])
        yy += y[i] * y[i]
    if ys > 1e-300:  # the curvature condition (Armijo alone does not guarantee it)
        if state[W_BFGS_UPDATES] == 0.0 and not gauss_newton and settings[S_BFGS_SCALE_H0] != 0.0:
            state[W_BFGS_SCALE] = ys / yy
            _reset_inverse_hessian(H, J, held, gauss_newton, state[W_BFGS_SCALE])
        rho = 1.0 / ys
        Hy = H @ y
        yHy = _dot(y, Hy)
        for i in range(N_JOINTS):
            si = q_t[i] - q[i]
            for j in range(N_JOINTS):
                sj = q_t[j] - q[j]
                # (I - rho s y^T) H (I - rho y s^T) + rho s s^T, expanded
                H[i, j] += (rho * rho * yHy + rho) * si * sj - rho * (Hy[i] * sj + si * Hy[j])
        state[W_BFGS_UPDATES] += 1.0
    free_gradient_sq = 0.0
    for i in range(N_JOINTS):
        if not held[i]:
            free_gradient_sq += g_t[i] * g_t[i]
    return phi_t, math.sqrt(free_gradient_sq) <= settings[S_BFGS_EPSILON], -1  # eq. 3.12


def _make_local_search(method):
    """Return the compiled local search of one method (``M_NR``, ``M_LM`` or ``M_BFGS``).

    ``method`` is a constant of the compiled function: numba prunes the other methods' branches
    before typing, so each search compiles only its own step.
    """

    @numba.njit(cache=True)
    def local_search(q0, model, T_target, elbow_target, sqrt_w, settings, q_out, errors_out):
        """Run one local search from ``q0``; every iterate stays within the joint limits.

        Parameters
        ----------
        q0 : (7,) seed [rad], clamped into the limits first.
        model : (6, 7) model stack (module notes).
        T_target : (4, 4) target pose of frame 7, base frame.
        elbow_target : (3,) elbow target [m], base frame.
        sqrt_w : (3,) square roots of the position, orientation and elbow weights (elbow 0:
            no elbow target).
        settings : (N_SETTINGS,) options, indices ``S_*`` (``S_HAS_ELBOW``: an elbow trade-off).
        q_out : (7,) output, the last iterate.
        errors_out : (3,) output, the errors of the last iterate (as :func:`evaluate`).

        Returns
        -------
        iterations : int
            Steps taken.
        reason : int
            Stop reason, one of ``R_*``.
        phi : float
            Objective of the last iterate.

        Notes
        -----
        Before a step the search stops on a non-finite phi, on the tolerances (when allowed,
        see :func:`_within_tolerance`) and on a stall: phi above ``stall_ratio`` times its value
        ``stall_window`` steps earlier (only without an elbow target). After a step it stops on
        the method's own rule and, with an elbow target, once phi decreased by no more than the
        fraction ``elbow_ftol``. The step itself may end the search (LM: no damping decreases
        phi; BFGS: no descent direction or a failed line search). With ``max_iterations = 0``
        it only evaluates the clamped seed.
        """
        max_iterations = int(settings[S_MAX_ITERATIONS])
        phi_history = np.empty(max_iterations + 1)
        problem = (model, T_target, elbow_target, sqrt_w, np.empty((N_JOINTS + 1, 4, 4)))
        current, trial = _new_points()
        _clip_into(q0, model[4], model[5], current[0])  # the seed, clamped into the limits
        phi = _evaluate_point(problem, current)
        if method == M_LM:
            work = _lm_work(settings)
        elif method == M_NR:
            work = _nr_work()
        else:
            work = _bfgs_work(settings, current)
        iterations, reason = max_iterations, R_MAX_ITERATIONS
        for iteration in range(max_iterations):
            stop = _early_stop(iteration, phi, current[3], phi_history, settings)
            if stop >= 0:
                iterations, reason = iteration, stop
                break
            if method == M_LM:
                phi_t, method_done, stop = _lm_step(settings, problem, current, phi, trial, work)
            elif method == M_NR:
                phi_t, method_done, stop = _nr_step(settings, problem, current, phi, trial, work)
            else:
                phi_t, method_done, stop = _bfgs_step(settings, problem, current, phi, trial, work)
            if stop >= 0:
                iterations, reason = iteration, stop
                break
            current, trial = trial, current  # take the step
            stop = _stop_after_step(phi, phi_t, method_done, settings)
            phi = phi_t
            if stop >= 0:
                iterations, reason = iteration + 1, stop
                break
        else:
            reason = R_CONVERGED if _within_tolerance(current[3], settings) else R_MAX_ITERATIONS
        q_out[:] = current[0]
        errors_out[:] = current[3]
        return iterations, reason, phi

    return local_search


nr_search = _make_local_search(M_NR)
lm_search = _make_local_search(M_LM)
bfgs_search = _make_local_search(M_BFGS)
