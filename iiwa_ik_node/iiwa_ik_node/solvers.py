"""Inverse kinematics of the iiwa: Newton-Raphson, Levenberg-Marquardt and BFGS (thesis ch. 3).

All three minimise the weighted objective of the thesis (eq. 3.5)

    phi(q) = 1/2 e^T W e,   e = [vec(T_target[:3, :] - T(q)[:3, :]),  elbow_target - elbow(q)]

with ``W`` diagonal: ``weights.position`` on the 3 position entries, ``weights.orientation`` on the
9 rotation entries and ``weights.elbow`` on the 3 elbow entries (zero without an elbow target).

* ``nr``: full Newton-Raphson steps ``dq = J^+ e`` (minimum-norm pseudo-inverse, eq. 3.1-3.3),
  stopped by the relative change of T (eq. 3.4).
* ``lm``: damped least squares ``(J^T W J + lambda^2 I) dq = J^T W e`` (eq. 3.6-3.8) with the
  thesis's damping rule (eq. 3.9): try ``lambda / nu``, then ``lambda``, then ``lambda nu^w`` with
  the smallest ``w`` that decreases phi; stopped by ``phi <= phi_max`` (eq. 3.10).
* ``bfgs``: quasi-Newton with the inverse-Hessian update (eq. 3.13-3.18), ``H_0 = I`` as in the
  thesis or (default) the inverse Gauss-Newton Hessian, and either
  Armijo backtracking (eq. 3.19, as in the thesis) or a strong-Wolfe line search (eq. 3.19-3.20,
  the thesis's future work); stopped by ``|grad phi| <= epsilon`` (eq. 3.12).

Every method also stops as soon as the pose meets the tolerances (``position_tolerance`` [m],
``rotation_tolerance`` [rad], geodesic angle), which is also the success criterion.

Joint limits: every iterate stays inside them. NR and LM freeze the joints that sit on a limit
and push outwards and solve the step again for the others (clamping, as in the clamping weighted
least-norm method); BFGS searches along a feasible direction (projected gradient, step capped at
the first limit). Solutions are therefore always within ``model.q_min .. model.q_max``.

Elbow target: a soft, secondary target. The weighted objective trades the elbow against the pose;
afterwards a few pose-only damped Gauss-Newton steps (minimum-norm, so they do not move the
arm along its self-motion) restore the pose to tolerance, and the elbow stays where the trade-off
put it, as near its target as the redundancy allows.

Non-convergence is reported in the result (``success``, ``reason``), never raised.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields, replace
from enum import Enum
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import _ik_kernels as kernels
from .kinematics import IIWA14, N_JOINTS, RobotModel


ROTATION_DEFECT_TOLERANCE = 1e-6  # max |R^T R - I| accepted in a target


class Method(str, Enum):
    """IK method."""

    NR = "nr"
    LM = "lm"
    BFGS = "bfgs"


class Reason(str, Enum):
    """Why a solve stopped."""

    CONVERGED = "converged"  # pose within tolerance (and the elbow trade-off settled)
    METHOD_CRITERION = "method_criterion"  # the method's own rule (eq. 3.4, 3.10, 3.12) fired
    MAX_ITERATIONS = "max_iterations"
    STALLED = "stalled"  # LM damping ran away / no decrease possible
    LINE_SEARCH_FAILED = "line_search_failed"
    SINGULAR = "singular"
    TIME_BUDGET = "time_budget"
    NON_FINITE = "non_finite"


class InitialHessian(str, Enum):
    """BFGS's H_0 (and H after a change of the joints held by limits)."""

    IDENTITY = "identity"  # the thesis
    GAUSS_NEWTON = "gauss_newton"  # (J^T W J + mu I)^-1: the structure of a least-squares problem


GAUSS_NEWTON_REGULARISATION = 1e-6  # mu as a fraction of trace(J^T W J): J^T W J has rank 6 of 7


class LineSearch(str, Enum):
    """BFGS line search."""

    ARMIJO = "armijo"
    WOLFE = "wolfe"


@dataclass(frozen=True)
class IKWeights:
    """Diagonal of W: position [1/m^2], orientation (rotation-matrix entries), elbow [1/m^2]."""

    position: float = 1.0
    orientation: float = 1.0
    elbow: float = 0.1

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
                raise ValueError(f"weight {f.name}={value!r} must be a finite number >= 0")
        if self.position <= 0.0 or self.orientation <= 0.0:
            raise ValueError(f"position and orientation weights must be > 0, got {self}")


@dataclass(frozen=True)
class IKOptions:
    """Solver options; defaults are tuned for speed, :meth:`thesis` gives Table 5.2's values.

    Attributes
    ----------
    max_iterations : iteration budget of one local search.
    position_tolerance, rotation_tolerance : success criterion [m], [rad].
    stop_at_tolerance : stop as soon as the pose meets the tolerances (otherwise only the
        method's own rule stops it).
    nr_epsilon : eq. 3.4 relative change of T.
    lm_phi_max, lm_nu, lm_lambda0 : eq. 3.10 and 3.9; ``lm_lambda_max`` ends a run-away damping.
    bfgs_epsilon, bfgs_alpha0, bfgs_beta, bfgs_c1, bfgs_c2 : eq. 3.12, 3.19, 3.20.
    bfgs_line_search : ``wolfe`` or ``armijo``.
    bfgs_initial_hessian : ``gauss_newton`` (default) starts from ``(J^T W J + mu I)^-1``;
        ``identity`` is the thesis's ``H_0 = I``.
    bfgs_scale_initial_hessian : with ``identity``, scale ``H_0`` by ``y^T s / y^T y`` before the
        first update (Nocedal and Wright eq. 6.20); the thesis keeps ``H_0 = I``.
    elbow_ftol : with an elbow target, stop when phi decreases by less than this fraction.
    restarts : random restarts (seeds uniform within the limits) after a failed local search.
    time_budget_s : wall-clock budget of the whole solve, restarts included (None: no limit);
        checked between iterations.
    restart_seed : seed of the restart generator (restarts are reproducible).
    """

    max_iterations: int = 100
    position_tolerance: float = 1e-6
    rotation_tolerance: float = 1e-6
    stop_at_tolerance: bool = True
    nr_epsilon: float = 1e-12
    lm_phi_max: float = 1e-20
    lm_nu: float = 2.0
    lm_lambda0: float = 1e-3
    lm_lambda_max: float = 1e4
    bfgs_epsilon: float = 1e-12
    bfgs_alpha0: float = 1.0
    bfgs_beta: float = 0.5
    bfgs_c1: float = 1e-4
    bfgs_c2: float = 0.9
    bfgs_line_search: LineSearch = LineSearch.WOLFE
    bfgs_scale_initial_hessian: bool = True
    bfgs_initial_hessian: InitialHessian = InitialHessian.GAUSS_NEWTON
    elbow_ftol: float = 1e-10
    restarts: int = 0
    time_budget_s: float | None = None
    restart_seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "bfgs_line_search", LineSearch(self.bfgs_line_search))
        object.__setattr__(self, "bfgs_initial_hessian", InitialHessian(self.bfgs_initial_hessian))
        if not (isinstance(self.max_iterations, int) and self.max_iterations >= 1):
            raise ValueError(f"max_iterations={self.max_iterations!r} must be an integer >= 1")
        if not (isinstance(self.restarts, int) and self.restarts >= 0):
            raise ValueError(f"restarts={self.restarts!r} must be an integer >= 0")
        positive = ("position_tolerance", "rotation_tolerance", "nr_epsilon", "lm_phi_max", "lm_lambda0",
                    "lm_lambda_max", "bfgs_epsilon", "bfgs_alpha0", "elbow_ftol")
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name}={value!r} must be finite and > 0")
        if not self.lm_nu > 1.0:
            raise ValueError(f"lm_nu={self.lm_nu!r} must be > 1")
        if not 0.0 < self.bfgs_beta < 1.0:
            raise ValueError(f"bfgs_beta={self.bfgs_beta!r} must be in (0, 1)")
        if not 0.0 < self.bfgs_c1 < self.bfgs_c2 < 1.0:
            raise ValueError(f"need 0 < bfgs_c1 < bfgs_c2 < 1, got {self.bfgs_c1=} {self.bfgs_c2=}")
        if self.time_budget_s is not None and not self.time_budget_s > 0.0:
            raise ValueError(f"time_budget_s={self.time_budget_s!r} must be > 0 or None")

    @classmethod
    def thesis(cls, **overrides: Any) -> "IKOptions":
        """Table 5.2: NR eps 1e-12; LM phi_max 1e-20, nu 1.1, lambda_0 5e-5; BFGS eps 1e-12,
        alpha_0 1, beta 0.5, c1 1e-4 with Armijo backtracking and H_0 = I."""
        values: dict[str, Any] = dict(nr_epsilon=1e-12, lm_phi_max=1e-20, lm_nu=1.1, lm_lambda0=5e-5, bfgs_epsilon=1e-12,
                                      bfgs_alpha0=1.0, bfgs_beta=0.5, bfgs_c1=1e-4,
                                      bfgs_line_search=LineSearch.ARMIJO, bfgs_scale_initial_hessian=False,
                                      bfgs_initial_hessian=InitialHessian.IDENTITY)
        values.update(overrides)
        return cls(**values)


@dataclass(frozen=True)
class IKResult:
    """Outcome of a solve. ``q`` [rad, DH convention] is always within the model's joint limits.

    ``position_error`` [m] and ``rotation_error`` [rad] are those of ``q``; ``elbow_error`` [m] is
    the distance of the elbow to its target (nan without one). ``iterations`` counts the steps of
    all local searches; ``restarts`` the random restarts used.
    """

    q: NDArray[np.float64]
    success: bool
    iterations: int
    position_error: float
    rotation_error: float
    reason: Reason
    method: Method
    elbow_error: float = math.nan
    restarts: int = 0
    objective: float = math.nan


class _Problem:
    """One target: the model, the weighted residual, scratch buffers (reused across iterations)."""

    __slots__ = ("model", "T_target", "elbow_target", "has_elbow", "sqrt_w", "frames")

    def __init__(self, model: RobotModel, T_target, elbow_target, weights: IKWeights, use_elbow: bool = True):
        self.model = model
        self.T_target = T_target
        self.has_elbow = elbow_target is not None and use_elbow
        self.elbow_target = elbow_target if elbow_target is not None else _ZERO3
        self.sqrt_w = (math.sqrt(weights.position), math.sqrt(weights.orientation),
                       math.sqrt(weights.elbow) if self.has_elbow else 0.0)
        self.frames = np.empty((N_JOINTS + 1, 4, 4))

    def evaluate(self, q: NDArray[np.float64]) -> "_Point":
        point = _Point(q)
        m = self.model
        point.phi = kernels.evaluate(q, m.a, m.cos_alpha, m.sin_alpha, m.d, self.T_target, self.elbow_target,
                                     self.sqrt_w[0], self.sqrt_w[1], self.sqrt_w[2], self.frames,
                                     point.residual, point.jacobian, point.errors)
        return point


_ZERO3 = np.zeros(3)


class _Point:
    """An evaluated iterate: q, phi, weighted residual and Jacobian, unweighted errors."""

    __slots__ = ("q", "phi", "residual", "jacobian", "errors")

    def __init__(self, q):
        self.q = q
        self.phi = math.nan
        self.residual = np.empty(kernels.N_ROWS)
        self.jacobian = np.empty((kernels.N_ROWS, N_JOINTS))
        self.errors = np.empty(3)


class _StopSearch(Exception):
    def __init__(self, reason: Reason):
        self.reason = reason


class _LocalSearch:
    """Owns the iteration loop (budget, tolerances, stop reasons); methods implement ``step``."""

    method: Method

    def __init__(self, problem: _Problem, options: IKOptions, deadline: float | None = None):
        self.problem = problem
        self.options = options
        self.deadline = deadline  # time.perf_counter() value that ends the search
        self.q_min = problem.model.q_min
        self.q_max = problem.model.q_max

    def pose_within_tolerance(self, point: _Point) -> bool:
        return (point.errors[0] < self.options.position_tolerance
                and point.errors[1] < self.options.rotation_tolerance)

    def run(self, q0: NDArray[np.float64]) -> tuple[_Point, int, Reason]:
        options = self.options
        point = self.problem.evaluate(q0)
        self.start(point)
        has_elbow = self.problem.has_elbow
        for iteration in range(options.max_iterations):
            if not math.isfinite(point.phi):
                return point, iteration, Reason.NON_FINITE
            if options.stop_at_tolerance and not has_elbow and self.pose_within_tolerance(point):
                return point, iteration, Reason.CONVERGED
            if self.deadline is not None and time.perf_counter() >= self.deadline:
                return point, iteration, Reason.TIME_BUDGET
            try:
                new_point = self.step(point)
            except _StopSearch as stop:
                return point, iteration, stop.reason
            if self.method_criterion(point, new_point):
                return new_point, iteration + 1, Reason.METHOD_CRITERION
            if has_elbow and point.phi - new_point.phi <= options.elbow_ftol * point.phi:
                return new_point, iteration + 1, Reason.CONVERGED
            point = new_point
        if options.stop_at_tolerance and not has_elbow and self.pose_within_tolerance(point):
            return point, options.max_iterations, Reason.CONVERGED
        return point, options.max_iterations, Reason.MAX_ITERATIONS

    def start(self, point: _Point) -> None:
        """Per-search initialisation (damping, Hessian estimate)."""

    def step(self, point: _Point) -> _Point:
        raise NotImplementedError

    def method_criterion(self, old: _Point, new: _Point) -> bool:
        return False


class _NewtonRaphson(_LocalSearch):
    method = Method.NR

    def step(self, point: _Point) -> _Point:
        # minimum-norm step J^+ e (the 12x7 pose Jacobian has rank 6 at most); joints held by a
        # limit are frozen and the step solved again for the others
        q = point.q
        free = np.ones(N_JOINTS, dtype=bool)
        delta = np.zeros(N_JOINTS)
        for _ in range(N_JOINTS):
            delta[:] = 0.0
            delta[free] = np.linalg.lstsq(point.jacobian[:, free], point.residual, rcond=1e-12)[0]
            held = free & (((q >= self.q_max) & (delta > 0)) | ((q <= self.q_min) & (delta < 0)))
            if not held.any():
                break
            free &= ~held
        return self.problem.evaluate(np.clip(q + delta, self.q_min, self.q_max))

    def method_criterion(self, old: _Point, new: _Point) -> bool:
        # eq. 3.4: |T(q_k) - T(q_k+1)| / |T(q_k)| <= eps, with the (weighted) 12 pose entries
        change = np.linalg.norm(old.residual[:kernels.N_POSE_ROWS] - new.residual[:kernels.N_POSE_ROWS])
        scale = np.linalg.norm(self.problem.T_target[:3, :])
        return change <= self.options.nr_epsilon * scale


class _LevenbergMarquardt(_LocalSearch):
    method = Method.LM

    def start(self, point: _Point) -> None:
        self.damping = self.options.lm_lambda0

    def _trial(self, point: _Point, lam: float) -> _Point | None:
        q = np.empty(N_JOINTS)
        if not kernels.bounded_damped_step(point.jacobian, point.residual, lam * lam, point.q,
                                           self.q_min, self.q_max, q):
            return None
        trial = self.problem.evaluate(q)
        return trial if trial.phi <= point.phi else None

    def step(self, point: _Point) -> _Point:
        nu = self.options.lm_nu
        lam = self.damping
        # eq. 3.9: lambda / nu if that decreases phi, else lambda, else lambda nu^w, smallest w
        trial = self._trial(point, lam / nu)
        if trial is not None:
            self.damping = lam / nu
            return trial
        trial = self._trial(point, lam)
        if trial is not None:
            return trial
        while lam < self.options.lm_lambda_max:
            lam *= nu
            trial = self._trial(point, lam)
            if trial is not None:
                self.damping = lam
                return trial
        raise _StopSearch(Reason.STALLED)

    def method_criterion(self, old: _Point, new: _Point) -> bool:
        return new.phi <= self.options.lm_phi_max  # eq. 3.10


class _BFGS(_LocalSearch):
    method = Method.BFGS

    def start(self, point: _Point) -> None:
        self.scale = 1.0
        self.updates = 0
        self.held = np.zeros(N_JOINTS, dtype=bool)
        self.g = np.empty(N_JOINTS)
        kernels.gradient(point.jacobian, point.residual, self.g)
        self._reset_hessian(point)

    def _reset_hessian(self, point: _Point) -> None:
        """H_0: the identity (thesis, scaled after the first step) or the inverse Gauss-Newton
        Hessian (J^T J + mu I)^-1 of the free joints at the current point."""
        self.updates = 0
        if self.options.bfgs_initial_hessian is InitialHessian.IDENTITY:
            self.H = np.eye(N_JOINTS) * self.scale
            return
        free = ~self.held
        J = point.jacobian[:, free]
        B = J.T @ J
        B[np.diag_indices_from(B)] += GAUSS_NEWTON_REGULARISATION * max(float(np.trace(B)), 1e-12)
        self.H = np.eye(N_JOINTS)
        self.H[np.ix_(free, free)] = np.linalg.inv(B)

    def _free_direction(self, point: _Point, g) -> NDArray[np.float64]:
        """Quasi-Newton direction over the joints not held by a limit (projected BFGS).

        A joint is held when it sits on a limit and the gradient, or the direction, pushes it
        outwards. When the held set changes, H restarts: the inverse Hessian of the full problem
        says nothing about the reduced one. Held joints get no step, and the updates only see the
        free joints, so H stays block-diagonal between free and held joints."""
        q = point.q
        at_upper, at_lower = q >= self.q_max, q <= self.q_min
        held = (at_upper & (g < 0)) | (at_lower & (g > 0))
        for _ in range(N_JOINTS):
            if not np.array_equal(held, self.held):
                self.held = held
                self._reset_hessian(point)
            p = -(self.H @ np.where(held, 0.0, g))
            outwards = (at_upper & (p > 0)) | (at_lower & (p < 0))
            if not outwards.any():
                return p
            held = held | outwards
        return p

    def _max_step(self, q, p) -> float:
        """Largest alpha with q + alpha p inside the limits."""
        with np.errstate(divide="ignore", invalid="ignore"):
            to_limit = np.where(p > 0, (self.q_max - q) / p, np.where(p < 0, (self.q_min - q) / p, np.inf))
        return float(to_limit.min())

    def step(self, point: _Point) -> _Point:
        options = self.options
        g = self.g
        p = self._free_direction(point, g)
        slope = float(g @ p)
        if not slope < 0.0:  # H lost positive definiteness: restart it
            self._reset_hessian(point)
            p = self._free_direction(point, g)
            slope = float(g @ p)
            if not slope < 0.0:
                raise _StopSearch(Reason.LINE_SEARCH_FAILED)
        alpha_max = self._max_step(point.q, p)
        if options.bfgs_line_search is LineSearch.WOLFE:
            new_point, g_new = self._wolfe(point, p, slope, alpha_max)
        else:
            new_point, g_new = self._armijo(point, p, slope, alpha_max)
        s = new_point.q - point.q
        y = np.where(self.held, 0.0, g_new - g)
        ys = float(y @ s)
        if ys > 1e-300:  # curvature condition; Armijo alone does not guarantee it
            if (self.updates == 0 and options.bfgs_scale_initial_hessian
                    and options.bfgs_initial_hessian is InitialHessian.IDENTITY):
                self.scale = ys / float(y @ y)
                self.H = np.eye(N_JOINTS) * self.scale
            rho = 1.0 / ys
            Hy = self.H @ y
            # eq. 3.17 expanded: (I - rho s y^T) H (I - rho y s^T) + rho s s^T
            self.H += (rho * rho * float(y @ Hy) + rho) * np.outer(s, s) - rho * (np.outer(Hy, s) + np.outer(s, Hy))
            self.updates += 1
        self.g = g_new
        return new_point

    def _at(self, point: _Point, p, alpha: float):
        q = np.clip(point.q + alpha * p, self.q_min, self.q_max)
        trial = self.problem.evaluate(q)
        g = np.empty(N_JOINTS)
        kernels.gradient(trial.jacobian, trial.residual, g)
        return trial, g

    def _armijo(self, point: _Point, p, slope: float, alpha_max: float):
        options = self.options
        alpha = min(options.bfgs_alpha0, alpha_max)
        while alpha > 1e-16:
            trial, g = self._at(point, p, alpha)
            if trial.phi <= point.phi + options.bfgs_c1 * alpha * slope:  # eq. 3.19
                return trial, g
            alpha *= options.bfgs_beta
        raise _StopSearch(Reason.LINE_SEARCH_FAILED)

    def _wolfe(self, point: _Point, p, slope: float, alpha_max: float):
        """Strong Wolfe conditions (Nocedal and Wright, algorithms 3.5 and 3.6), capped at alpha_max."""
        options = self.options
        c1, c2 = options.bfgs_c1, options.bfgs_c2
        phi0 = point.phi
        alpha_prev, phi_prev, dphi_prev = 0.0, phi0, slope
        alpha = min(options.bfgs_alpha0, alpha_max)
        prev_trial = None
        for _ in range(20):
            trial, g = self._at(point, p, alpha)
            dphi = float(g @ p)
            if trial.phi > phi0 + c1 * alpha * slope or (prev_trial is not None and trial.phi >= phi_prev):
                return self._zoom(point, p, slope, alpha_prev, phi_prev, dphi_prev, alpha, trial.phi, dphi,
                                  prev_trial)
            if abs(dphi) <= -c2 * slope:
                return trial, g
            if dphi >= 0.0:
                return self._zoom(point, p, slope, alpha, trial.phi, dphi, alpha_prev, phi_prev, dphi_prev,
                                  (trial, g))
            if alpha >= alpha_max:  # the minimum along p lies beyond the first joint limit
                return trial, g
            prev_trial = (trial, g)
            alpha_prev, phi_prev, dphi_prev = alpha, trial.phi, dphi
            alpha = min(2.0 * alpha, alpha_max)
        return prev_trial if prev_trial is not None else (trial, g)

    def _zoom(self, point, p, slope, a_lo, phi_lo, dphi_lo, a_hi, phi_hi, dphi_hi, best):
        c1, c2 = self.options.bfgs_c1, self.options.bfgs_c2
        phi0 = point.phi
        for _ in range(30):
            # cubic-free safeguarded quadratic interpolation on [a_lo, a_hi]
            width = a_hi - a_lo
            denom = 2.0 * (phi_hi - phi_lo - dphi_lo * width)
            alpha = a_lo - dphi_lo * width * width / denom if denom > 0 else a_lo + 0.5 * width
            lo, hi = sorted((a_lo, a_hi))
            if not (lo + 0.1 * (hi - lo) <= alpha <= hi - 0.1 * (hi - lo)):
                alpha = 0.5 * (a_lo + a_hi)
            trial, g = self._at(point, p, alpha)
            dphi = float(g @ p)
            if trial.phi > phi0 + c1 * alpha * slope or trial.phi >= phi_lo:
                a_hi, phi_hi, dphi_hi = alpha, trial.phi, dphi
            else:
                if abs(dphi) <= -c2 * slope:
                    return trial, g
                if dphi * (a_hi - a_lo) >= 0.0:
                    a_hi, phi_hi, dphi_hi = a_lo, phi_lo, dphi_lo
                a_lo, phi_lo, dphi_lo = alpha, trial.phi, dphi
                best = (trial, g)
            if abs(a_hi - a_lo) < 1e-16:
                break
        if best is not None and best[0].phi < phi0:
            return best
        raise _StopSearch(Reason.LINE_SEARCH_FAILED)

    def method_criterion(self, old: _Point, new: _Point) -> bool:
        return float(np.linalg.norm(self.g)) <= self.options.bfgs_epsilon  # eq. 3.12


_SEARCHES = {Method.NR: _NewtonRaphson, Method.LM: _LevenbergMarquardt, Method.BFGS: _BFGS}


class IKSolver:
    """A reusable solver: method, options, weights and model fixed, target and seed per call.

    Use this in loops (the node, benchmarks): it validates its configuration once.
    """

    def __init__(self, method: Method | str = Method.LM, options: IKOptions | None = None,
                 weights: IKWeights | None = None, model: RobotModel = IIWA14):
        try:
            self.method = Method(method)
        except ValueError as err:
            raise ValueError(f"method={method!r} must be one of {[m.value for m in Method]}") from err
        self.options = options if options is not None else IKOptions()
        self.weights = weights if weights is not None else IKWeights()
        self.model = model
        self._search = _SEARCHES[self.method]

    def solve(self, T_target: NDArray[np.float64], q_seed: NDArray[np.float64],
              elbow: NDArray[np.float64] | None = None) -> IKResult:
        """Solve for ``T_target`` (4x4, base frame) from ``q_seed`` (7, DH convention [rad])."""
        T_target, q_seed, elbow = _validate(T_target, q_seed, elbow)
        options, model = self.options, self.model
        deadline = None if options.time_budget_s is None else time.perf_counter() + options.time_budget_s
        problem = _Problem(model, T_target, elbow, self.weights)
        q0 = np.clip(q_seed, model.q_min, model.q_max)
        point, iterations, reason = self._search(problem, options, deadline).run(q0)
        point, reason = self._finish(problem, point, reason)
        best, best_reason, total = point, reason, iterations
        restarts = 0
        rng = None  # made on the first restart, from the seed: every solve restarts the same way
        while not self._successful(best) and restarts < options.restarts:
            if deadline is not None and time.perf_counter() >= deadline:
                best_reason = Reason.TIME_BUDGET
                break
            restarts += 1
            rng = rng if rng is not None else np.random.default_rng(options.restart_seed)
            point, iterations, reason = self._search(problem, options, deadline).run(
                rng.uniform(model.q_min, model.q_max))
            point, reason = self._finish(problem, point, reason)
            total += iterations
            if self._successful(point) or point.phi < best.phi:
                best, best_reason = point, reason
        return self._result(problem, best, total, best_reason, restarts)

    def _finish(self, problem: _Problem, point: _Point, reason: Reason) -> tuple[_Point, Reason]:
        """With an elbow target: restore the pose by minimum-norm pose-only steps (see module doc)."""
        if not problem.has_elbow or not math.isfinite(point.phi):
            return point, reason
        pose_only = _Problem(problem.model, problem.T_target, None, self.weights)
        polish = _LevenbergMarquardt(pose_only, replace(self.options, max_iterations=20, lm_lambda0=1e-6))
        polished, _, polish_reason = polish.run(point.q)
        # report the elbow error of the polished solution with the full objective
        final = problem.evaluate(polished.q)
        return final, (reason if polish_reason is Reason.CONVERGED else polish_reason)

    def _successful(self, point: _Point) -> bool:
        return (point.errors[0] < self.options.position_tolerance
                and point.errors[1] < self.options.rotation_tolerance)

    def _result(self, problem: _Problem, point: _Point, iterations: int, reason: Reason, restarts: int) -> IKResult:
        success = self._successful(point) and math.isfinite(point.phi)
        if success and reason is not Reason.CONVERGED and reason is not Reason.METHOD_CRITERION:
            reason = Reason.CONVERGED  # e.g. within tolerance at the budget's last iterate
        return IKResult(q=point.q, success=success, iterations=iterations,
                        position_error=float(point.errors[0]), rotation_error=float(point.errors[1]),
                        reason=reason, method=self.method,
                        elbow_error=float(point.errors[2]) if problem.has_elbow else math.nan,
                        restarts=restarts, objective=float(point.phi))


def _validate(T_target, q_seed, elbow):
    T_target = np.ascontiguousarray(T_target, dtype=np.float64)
    if T_target.shape != (4, 4):
        raise ValueError(f"T_target must be 4x4, got shape {T_target.shape}")
    if not kernels.pose_defect(T_target) <= ROTATION_DEFECT_TOLERANCE:
        raise ValueError("T_target is not a finite pose with a rotation matrix (orthonormal, det +1)")
    q_seed = np.asarray(q_seed, dtype=np.float64)
    if q_seed.shape != (N_JOINTS,) or not math.isfinite(q_seed.sum()):
        raise ValueError(f"q_seed must be 7 finite joint angles, got {q_seed!r}")
    if elbow is not None:
        elbow = np.asarray(elbow, dtype=np.float64)
        if elbow.shape != (3,) or not math.isfinite(elbow.sum()):
            raise ValueError(f"elbow must be 3 finite coordinates [m], got {elbow!r}")
    return T_target, q_seed, elbow


@lru_cache(maxsize=64)
def _cached_solver(method: str, options: IKOptions, weights: IKWeights | None, model: RobotModel) -> IKSolver:
    return IKSolver(method, options, weights, model)


_DEFAULT_OPTIONS = IKOptions()


def solve(T_target: NDArray[np.float64], q_seed: NDArray[np.float64], method: Method | str = "lm", *,
          elbow: NDArray[np.float64] | None = None, weights: IKWeights | None = None,
          model: RobotModel = IIWA14, **options) -> IKResult:
    """Solve the IK of ``T_target`` (4x4 pose of frame 7 in the base frame) from ``q_seed``.

    Parameters
    ----------
    T_target : (4, 4) homogeneous transform, base frame, metres.
    q_seed : (7,) initial joint angles [rad], DH convention (clamped into the limits).
    method : ``'lm'`` (default), ``'nr'`` or ``'bfgs'``.
    elbow : optional (3,) elbow target [m], base frame.
    weights : :class:`IKWeights`; default position 1, orientation 1, elbow 0.1.
    model : robot model (tool length, limits).
    **options : fields of :class:`IKOptions` (e.g. ``max_iterations=50, restarts=20``).

    Returns
    -------
    IKResult
        Frozen result with ``q``, ``success``, ``iterations``, errors and ``reason``.
    """
    try:
        opts = replace(_DEFAULT_OPTIONS, **options) if options else _DEFAULT_OPTIONS
    except TypeError as err:
        known = [f.name for f in fields(IKOptions)]
        raise ValueError(f"unknown IK option in {sorted(options)}; known: {known}") from err
    method = method.value if isinstance(method, Method) else str(method)
    return _cached_solver(method, opts, weights, model).solve(T_target, q_seed, elbow)
