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
put it, as near its target as the redundancy allows. A target further than ``elbow_max_pull_m``
from the seed's elbow pulls from that distance, and should the pose still not be restored, the
pose is solved alone from the seed: an elbow target never costs the pose.

Non-convergence is reported in the result (``success``, ``reason``), never raised.

Each local search is one compiled call (``_ik_kernels``, numba); this module owns the options,
the random restarts and time budget, the elbow polish and the results.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields, replace
from enum import Enum
from functools import lru_cache
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from iiwa_common.kinematics import IIWA14, N_JOINTS, RobotModel, elbow_position, forward_kinematics

from . import _ik_kernels as kernels

ROTATION_DEFECT_TOLERANCE = 1e-6  # max |R^T R - I| accepted in a target
MAX_ITERATIONS_LIMIT = 100_000  # per local search
DEFAULT_STALL_WINDOW = 10


def _is_integer(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _is_real(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
        value, (bool, np.bool_)
    )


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
    # no decrease possible (LM damping ran away) or too slow (see stall_window)
    STALLED = "stalled"
    LINE_SEARCH_FAILED = "line_search_failed"
    TIME_BUDGET = "time_budget"
    NON_FINITE = "non_finite"


class InitialHessian(str, Enum):
    """BFGS's H_0 (and H after a change of the joints held by limits)."""

    IDENTITY = "identity"  # the thesis
    GAUSS_NEWTON = "gauss_newton"  # (J^T W J + mu I)^-1: the structure of a least-squares problem


class LineSearch(str, Enum):
    """BFGS line search."""

    ARMIJO = "armijo"
    WOLFE = "wolfe"


@dataclass(frozen=True)
class IKWeights:
    """Diagonal of W: position [1/m^2], orientation (rotation-matrix entries), elbow [1/m^2].

    Only the ratios matter: the solver divides all three by ``max(position, orientation)``, so
    its thresholds (``lm_phi_max``, ``bfgs_epsilon``, the damping) keep their meaning.
    """

    position: float = 1.0
    orientation: float = 1.0
    elbow: float = 0.1

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (_is_real(value) and math.isfinite(value) and value >= 0.0):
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
    elbow_max_pull_m : an elbow target further than this from the seed's elbow is moved to this
        distance (same direction) for the solve: a far target pulls the elbow towards it without
        trading the pose away; warm-started solves get there step by step.
    stall_window, stall_ratio : end a search as stalled when phi fell by less than the factor
        ``stall_ratio`` over the last ``stall_window`` iterations (a local minimum, often with
        joints pinned on their limits, or an unreachable target), so that restarts or the next
        sample get the time. ``stall_window=None`` (default) applies a window of 10 only with
        restarts (a single slow search may still converge); ``0`` turns it off.
    restarts : random restarts (seeds uniform within the limits) after a failed local search.
    time_budget_s : wall-clock budget of the whole solve, restarts included (None: no limit);
        checked between local searches (one search is bounded by ``max_iterations``).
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
    elbow_max_pull_m: float = 0.1
    stall_window: int | None = None
    stall_ratio: float = 0.5
    restarts: int = 0
    time_budget_s: float | None = None
    restart_seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "bfgs_line_search", LineSearch(self.bfgs_line_search))
        object.__setattr__(self, "bfgs_initial_hessian", InitialHessian(self.bfgs_initial_hessian))
        for name, low, high in (
            ("max_iterations", 1, MAX_ITERATIONS_LIMIT),
            ("stall_window", 0, MAX_ITERATIONS_LIMIT),
            ("restarts", 0, None),
            ("restart_seed", 0, None),
        ):
            value = getattr(self, name)
            if name == "stall_window" and value is None:
                continue
            if not (_is_integer(value) and value >= low and (high is None or value <= high)):
                raise ValueError(
                    f"{name}={value!r} must be an integer in [{low}, {high or 'inf'}]"
                )
        if not 0.0 < self.stall_ratio <= 1.0:
            raise ValueError(f"stall_ratio={self.stall_ratio!r} must be in (0, 1]")
        positive = (
            "position_tolerance",
            "rotation_tolerance",
            "nr_epsilon",
            "lm_phi_max",
            "lm_lambda0",
            "lm_lambda_max",
            "bfgs_epsilon",
            "bfgs_alpha0",
            "elbow_ftol",
            "elbow_max_pull_m",
        )
        for name in positive:
            value = getattr(self, name)
            if not (_is_real(value) and math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name}={value!r} must be finite and > 0")
        if not 1.0 < self.lm_nu <= 1e3:
            raise ValueError(f"lm_nu={self.lm_nu!r} must be in (1, 1000]")
        if not (self.lm_lambda0 < self.lm_lambda_max and self.lm_lambda_max >= 1.0):
            raise ValueError(
                f"need lm_lambda0 < lm_lambda_max and lm_lambda_max >= 1, got "
                f"{self.lm_lambda0=} {self.lm_lambda_max=}"
            )
        if not 0.0 < self.bfgs_beta < 1.0:
            raise ValueError(f"bfgs_beta={self.bfgs_beta!r} must be in (0, 1)")
        if not 0.0 < self.bfgs_c1 < self.bfgs_c2 < 1.0:
            raise ValueError(
                f"need 0 < bfgs_c1 < bfgs_c2 < 1, got {self.bfgs_c1=} {self.bfgs_c2=}"
            )
        if self.time_budget_s is not None and not self.time_budget_s > 0.0:
            raise ValueError(f"time_budget_s={self.time_budget_s!r} must be > 0 or None")

    @classmethod
    def thesis(cls, **overrides: Any) -> "IKOptions":
        """Return the options of the thesis's Table 5.2, with ``overrides`` applied.

        NR eps 1e-12; LM phi_max 1e-20, nu 1.1, lambda_0 5e-5; BFGS eps 1e-12, alpha_0 1,
        beta 0.5, c1 1e-4 with Armijo backtracking and H_0 = I.
        """
        values: dict[str, Any] = dict(
            nr_epsilon=1e-12,
            lm_phi_max=1e-20,
            lm_nu=1.1,
            lm_lambda0=5e-5,
            bfgs_epsilon=1e-12,
            bfgs_alpha0=1.0,
            bfgs_beta=0.5,
            bfgs_c1=1e-4,
            bfgs_line_search=LineSearch.ARMIJO,
            bfgs_scale_initial_hessian=False,
            bfgs_initial_hessian=InitialHessian.IDENTITY,
        )
        values.update(overrides)
        return cls(**values)


class IKResult(NamedTuple):
    """Outcome of a solve (immutable; ``q`` is a read-only array).

    Attributes
    ----------
    q : (7,) joint angles [rad], DH convention, always within the model's joint limits.
    success : pose within ``position_tolerance`` and ``rotation_tolerance``.
    iterations : steps of all local searches.
    position_error, rotation_error : errors of ``q`` [m], [rad] (geodesic angle).
    reason : why the solve stopped.
    method : the method that solved.
    elbow_error : distance [m] of the elbow to its target (nan without one).
    restarts : random restarts used.
    objective : phi of ``q`` (against the elbow target, if any).

    Notes
    -----
    A named tuple rather than a frozen dataclass: it is built for every sample of a 1 kHz loop,
    and a named tuple is the cheaper to build.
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


_KERNELS = {
    Method.NR: kernels.nr_search,
    Method.LM: kernels.lm_search,
    Method.BFGS: kernels.bfgs_search,
}
_REASONS = (
    Reason.CONVERGED,
    Reason.METHOD_CRITERION,
    Reason.MAX_ITERATIONS,
    Reason.STALLED,
    Reason.LINE_SEARCH_FAILED,
    Reason.NON_FINITE,
)  # kernel codes R_*
_ZERO3 = np.zeros(3)
_POLISH_ITERATIONS = 20
_POLISH_LAMBDA0 = 1e-6


def _settings_vector(options: IKOptions, has_elbow: bool) -> NDArray[np.float64]:
    """Pack the options into the kernels' settings vector (indices ``kernels.S_*``)."""
    settings = np.zeros(kernels.N_SETTINGS)
    settings[kernels.S_MAX_ITERATIONS] = options.max_iterations
    settings[kernels.S_POSITION_TOLERANCE] = options.position_tolerance
    settings[kernels.S_ROTATION_TOLERANCE] = options.rotation_tolerance
    settings[kernels.S_STOP_AT_TOLERANCE] = options.stop_at_tolerance
    settings[kernels.S_HAS_ELBOW] = has_elbow
    settings[kernels.S_ELBOW_FTOL] = options.elbow_ftol
    # by default a stalled search is cut short only when a restart can use the time
    window = options.stall_window
    settings[kernels.S_STALL_WINDOW] = (
        (DEFAULT_STALL_WINDOW if options.restarts > 0 else 0) if window is None else window
    )
    settings[kernels.S_STALL_RATIO] = options.stall_ratio
    settings[kernels.S_NR_EPSILON] = options.nr_epsilon
    settings[kernels.S_LM_PHI_MAX] = options.lm_phi_max
    settings[kernels.S_LM_NU] = options.lm_nu
    settings[kernels.S_LM_LAMBDA0] = options.lm_lambda0
    settings[kernels.S_LM_LAMBDA_MAX] = options.lm_lambda_max
    settings[kernels.S_BFGS_EPSILON] = options.bfgs_epsilon
    settings[kernels.S_BFGS_ALPHA0] = options.bfgs_alpha0
    settings[kernels.S_BFGS_BETA] = options.bfgs_beta
    settings[kernels.S_BFGS_C1] = options.bfgs_c1
    settings[kernels.S_BFGS_C2] = options.bfgs_c2
    settings[kernels.S_BFGS_WOLFE] = options.bfgs_line_search is LineSearch.WOLFE
    settings[kernels.S_BFGS_SCALE_H0] = options.bfgs_scale_initial_hessian
    settings[kernels.S_BFGS_GAUSS_NEWTON_H0] = (
        options.bfgs_initial_hessian is InitialHessian.GAUSS_NEWTON
    )
    return settings


class _Search:
    """Outcome of one local search (a compiled kernel call)."""

    __slots__ = ("q", "errors", "iterations", "reason", "phi")

    def __init__(self, kernel, q0, model_stack, T_target, elbow_target, sqrt_w, settings):
        self.q = np.empty(N_JOINTS)
        self.errors = np.empty(3)
        self.iterations, code, self.phi = kernel(
            q0, model_stack, T_target, elbow_target, sqrt_w, settings, self.q, self.errors
        )
        self.reason = _REASONS[code]


class IKSolver:
    """A reusable solver: method, options, weights and model fixed, target and seed per call.

    Use this in loops (the node, benchmarks): it validates and packs its configuration once.
    """

    def __init__(
        self,
        method: Method | str = Method.LM,
        options: IKOptions | None = None,
        weights: IKWeights | None = None,
        model: RobotModel = IIWA14,
    ):
        try:
            self.method = Method(method)
        except ValueError as err:
            raise ValueError(
                f"method={method!r} must be one of {[m.value for m in Method]}"
            ) from err
        self.options = options if options is not None else IKOptions()
        self.weights = weights if weights is not None else IKWeights()
        self.model = model
        self._kernel = _KERNELS[self.method]
        self._model_stack = np.ascontiguousarray(
            np.stack(
                [model.a, model.cos_alpha, model.sin_alpha, model.d, model.q_min, model.q_max]
            )
        )
        w = self.weights
        # only the ratios matter; the thresholds keep their meaning
        scale = max(w.position, w.orientation)
        self._sqrt_w = np.sqrt(np.array([w.position, w.orientation, w.elbow]) / scale)
        self._sqrt_w_pose = np.sqrt(np.array([w.position, w.orientation, 0.0]) / scale)
        self._settings = _settings_vector(self.options, has_elbow=False)
        self._settings_elbow = _settings_vector(self.options, has_elbow=True)
        # minimum-norm pose-only LM steps that restore the pose after an elbow trade-off
        self._settings_polish = _settings_vector(
            replace(self.options, max_iterations=_POLISH_ITERATIONS, lm_lambda0=_POLISH_LAMBDA0),
            has_elbow=False,
        )
        self._settings_evaluate_only = self._settings_elbow.copy()  # a search of 0 iterations
        self._settings_evaluate_only[kernels.S_MAX_ITERATIONS] = 0

    def solve(
        self,
        T_target: NDArray[np.float64],
        q_seed: NDArray[np.float64],
        elbow: NDArray[np.float64] | None = None,
    ) -> IKResult:
        """Solve for ``T_target`` (4x4, base frame) from ``q_seed`` (7, DH convention [rad])."""
        T_target, q_seed, elbow = _validate(T_target, q_seed, elbow)
        options, model = self.options, self.model
        deadline = (
            None if options.time_budget_s is None else time.perf_counter() + options.time_budget_s
        )
        best = self._local_search(T_target, elbow, q_seed)  # the kernels clamp the seed
        iterations = best.iterations
        restarts = 0
        rng = None  # made on the first restart, from the seed: every solve restarts the same way
        while not self._successful(best) and restarts < options.restarts:
            if deadline is not None and time.perf_counter() >= deadline:
                best.reason = Reason.TIME_BUDGET
                break
            restarts += 1
            rng = rng if rng is not None else np.random.default_rng(options.restart_seed)
            search = self._local_search(T_target, elbow, rng.uniform(model.q_min, model.q_max))
            iterations += search.iterations
            if self._successful(search) or search.phi < best.phi:
                best = search
        return self._result(best, iterations, restarts, elbow is not None)

    def _local_search(self, T_target, elbow, q0) -> _Search:
        if elbow is None:
            return _Search(
                self._kernel,
                q0,
                self._model_stack,
                T_target,
                _ZERO3,
                self._sqrt_w_pose,
                self._settings,
            )
        # a far elbow target pulls at most elbow_max_pull_m: the trade-off never costs the pose
        elbow_seed = elbow_position(self.model.clip(q0), self.model)
        pull = elbow - elbow_seed
        distance = float(np.linalg.norm(pull))
        limit = self.options.elbow_max_pull_m
        pulled = elbow if distance <= limit else elbow_seed + pull * (limit / distance)
        traded = _Search(
            self._kernel,
            q0,
            self._model_stack,
            T_target,
            pulled,
            self._sqrt_w,
            self._settings_elbow,
        )
        iterations = traded.iterations
        if math.isfinite(traded.phi):
            polished = _Search(
                kernels.lm_search,
                traded.q,
                self._model_stack,
                T_target,
                _ZERO3,
                self._sqrt_w_pose,
                self._settings_polish,
            )
            iterations += polished.iterations
            reason = (
                traded.reason
                if polished.reason in (Reason.CONVERGED, Reason.METHOD_CRITERION)
                else polished.reason
            )
        if not (math.isfinite(traded.phi) and self._successful(polished)):
            # the elbow must never cost the pose: solve the pose alone from the seed
            polished = self._local_search(T_target, None, q0)
            iterations += polished.iterations
            reason = polished.reason
        # the elbow error and objective of the solution, against the real elbow target
        final = _Search(
            kernels.lm_search,
            polished.q,
            self._model_stack,
            T_target,
            elbow,
            self._sqrt_w,
            self._settings_evaluate_only,
        )
        final.iterations = iterations
        final.reason = reason
        return final

    def _successful(self, search: _Search) -> bool:
        return bool(
            search.errors[0] < self.options.position_tolerance
            and search.errors[1] < self.options.rotation_tolerance
        )

    def _result(
        self, search: _Search, iterations: int, restarts: int, has_elbow: bool
    ) -> IKResult:
        success = self._successful(search) and math.isfinite(search.phi)
        reason = search.reason
        if success and reason not in (Reason.CONVERGED, Reason.METHOD_CRITERION):
            reason = Reason.CONVERGED  # e.g. within tolerance at the budget's last iterate
        search.q.flags.writeable = False  # the result is frozen, its array too
        return IKResult(
            q=search.q,
            success=success,
            iterations=iterations,
            position_error=float(search.errors[0]),
            rotation_error=float(search.errors[1]),
            reason=reason,
            method=self.method,
            elbow_error=float(search.errors[2]) if has_elbow else math.nan,
            restarts=restarts,
            objective=float(search.phi),
        )


def _validate(T_target, q_seed, elbow):
    # fresh writable C arrays: numba compiles separate kernels for read-only or strided input
    T_target = np.array(T_target, dtype=np.float64, order="C")
    if T_target.shape != (4, 4):
        raise ValueError(f"T_target must be 4x4, got shape {T_target.shape}")
    if not kernels.pose_defect(T_target) <= ROTATION_DEFECT_TOLERANCE:
        raise ValueError(
            "T_target is not a finite pose with a rotation matrix (orthonormal, det +1), "
            f"a bottom row [0, 0, 0, 1] and a position within {kernels.MAX_POSITION_M:g} m"
        )
    q_seed = np.array(q_seed, dtype=np.float64, order="C")
    # all(map(math.isfinite, ...)) is cheaper than np.isfinite on 7 values
    if q_seed.shape != (N_JOINTS,) or not all(map(math.isfinite, q_seed.tolist())):
        raise ValueError(f"q_seed must be 7 finite joint angles, got {q_seed!r}")
    if elbow is not None:
        elbow = np.array(elbow, dtype=np.float64, order="C")
        if elbow.shape != (3,) or not all(map(math.isfinite, elbow.tolist())):
            raise ValueError(f"elbow must be 3 finite coordinates [m], got {elbow!r}")
    return T_target, q_seed, elbow


@lru_cache(maxsize=64)
def _cached_solver(
    method: str, options: IKOptions, weights: IKWeights | None, model: RobotModel
) -> IKSolver:
    return IKSolver(method, options, weights, model)


_DEFAULT_OPTIONS = IKOptions()


def solve(
    T_target: NDArray[np.float64],
    q_seed: NDArray[np.float64],
    method: Method | str = "lm",
    *,
    elbow: NDArray[np.float64] | None = None,
    weights: IKWeights | None = None,
    model: RobotModel = IIWA14,
    **options,
) -> IKResult:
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


def warm_up(model: RobotModel = IIWA14) -> list[IKResult]:
    """Compile, or load from numba's cache, every kernel now, so that no later solve pays for it.

    Call it before a real-time loop: compiling takes seconds on a fresh cache, loading it a
    fraction of one.

    Returns
    -------
    list of IKResult
        The warm-up solves, one per method with and one without an elbow target.
    """
    q_true = np.array([0.3, 0.5, -0.2, -1.1, 0.4, 0.9, 0.1])
    T = forward_kinematics(q_true, model)
    q_seed = q_true + 0.05
    return [
        IKSolver(method, model=model).solve(T, q_seed, elbow)
        for method in Method
        for elbow in (None, elbow_position(q_true, model))
    ]
