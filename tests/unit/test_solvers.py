"""IK solvers: round trips, joint limits, the thesis's sample case, elbow targets, validation."""

import math

import numpy as np
import pytest

from iiwa_common import kinematics as K
from iiwa_ik_node import solvers as S

METHODS = ["nr", "lm", "bfgs"]
MODEL = K.IIWA14


def cold_cases(n, seed, perturb_deg=45.0):
    """(q_true, q_seed, T_target): q_true uniform in the limits, seed within +-perturb_deg."""
    rng = np.random.default_rng(seed)
    cases = []
    for _ in range(n):
        q_true = rng.uniform(MODEL.q_min, MODEL.q_max)
        q_seed = MODEL.clip(q_true + np.deg2rad(rng.uniform(-perturb_deg, perturb_deg, 7)))
        cases.append((q_true, q_seed, K.forward_kinematics(q_true)))
    return cases


def assert_solution(result, T_target, tol=1e-6):
    """Check a result independently of its own flag: FK of q, and the joint limits."""
    position_error, rotation_error = K.pose_error(K.forward_kinematics(result.q), T_target)
    assert position_error < tol and rotation_error < tol, (
        result.reason,
        position_error,
        rotation_error,
    )
    assert MODEL.within_limits(result.q)
    assert result.success
    assert result.position_error == pytest.approx(position_error, abs=1e-12)
    assert result.rotation_error == pytest.approx(rotation_error, abs=1e-9)


@pytest.mark.parametrize("method", METHODS)
def test_fk_ik_fk_round_trips(method):
    solver = S.IKSolver(method, S.IKOptions(restarts=20))
    for _, q_seed, T in cold_cases(40, seed=11):
        assert_solution(solver.solve(T, q_seed), T)


@pytest.mark.parametrize("method", METHODS)
def test_round_trips_from_small_errors_need_few_iterations(method):
    """Within a degree, every method converges in one local search, fast."""
    for _, q_seed, T in cold_cases(30, seed=12, perturb_deg=1.0):
        result = S.solve(T, q_seed, method)
        assert_solution(result, T)
        assert result.restarts == 0 and result.iterations <= {"nr": 8, "lm": 8, "bfgs": 15}[method]


def test_success_flag_agrees_with_an_independent_check():
    """Single local searches from +-45 deg: some fail, and the flag must say which."""
    successes = 0
    for method in METHODS:
        for _, q_seed, T in cold_cases(30, seed=13):
            result = S.solve(T, q_seed, method)
            position_error, rotation_error = K.pose_error(K.forward_kinematics(result.q), T)
            assert result.success == (position_error < 1e-6 and rotation_error < 1e-6)
            assert isinstance(result.reason, S.Reason)
            successes += result.success
    assert successes >= 0.85 * 90


@pytest.mark.parametrize("method", METHODS)
def test_solutions_never_leave_the_joint_limits(method):
    """Reachable and unreachable targets, seeds on and outside the limits, tight margins."""
    rng = np.random.default_rng(14)
    model = K.iiwa14_model(limit_margin_rad=np.deg2rad(5.0))
    solver = S.IKSolver(method, S.IKOptions(max_iterations=30, restarts=2), model=model)
    for k in range(40):
        T = K.forward_kinematics(
            rng.uniform(K.IIWA14.q_min, K.IIWA14.q_max)
        )  # may need the margin
        if k % 3 == 0:
            T[:3, 3] = rng.uniform(-2.0, 2.0, 3)  # mostly out of reach
        q_seed = (
            rng.uniform(-4.0, 4.0, 7)
            if k % 2
            else np.where(rng.random(7) < 0.5, model.q_min, model.q_max)
        )
        result = solver.solve(T, q_seed)
        assert model.within_limits(result.q), (k, result.q)
        if not result.success:
            assert result.reason is not S.Reason.CONVERGED


def test_unreachable_target_returns_the_best_reachable_pose_flagged():
    T = K.forward_kinematics(np.zeros(7))
    T[:3, 3] = [0.0, 0.0, 2.0]  # 0.7 m above the straight-up arm's reach
    result = S.solve(T, np.deg2rad([0, 10, 0, -10, 0, 10, 0]), "lm")
    assert not result.success
    assert result.reason in (S.Reason.STALLED, S.Reason.MAX_ITERATIONS)
    # the nearest reachable point is the straight-up arm
    assert result.position_error == pytest.approx(2.0 - 1.2999, abs=1e-3)


class TestThesisSampleCase:
    """Table 5.4: target q = [0, -7, 0, -70, 0, 120, 0] deg with the initial error
    [-32, 16, 33, 38, -44, 39, -44] deg. q6 = 120 deg lies on its limit."""

    q_target = np.deg2rad([0, -7, 0, -70, 0, 120, 0])
    q_seed = q_target + np.deg2rad([-32, 16, 33, 38, -44, 39, -44])
    T = K.forward_kinematics(q_target)

    @pytest.mark.parametrize("method", METHODS)
    def test_solved_by_every_method(self, method):
        result = S.solve(self.T, self.q_seed, method)
        assert_solution(result, self.T)
        assert result.restarts == 0

    @pytest.mark.parametrize("method, max_iterations", [("nr", 100), ("lm", 100), ("bfgs", 2000)])
    def test_solved_with_the_thesis_parameters(self, method, max_iterations):
        """Table 5.2's values; the thesis's BFGS (H_0 = I, Armijo) crawls along the q6 limit
        that its unconstrained MATLAB run crossed (its solutions have q6 = 120.2-120.3 deg)."""
        result = S.IKSolver(method, S.IKOptions.thesis(max_iterations=max_iterations)).solve(
            self.T, self.q_seed
        )
        assert_solution(result, self.T)

    @pytest.mark.parametrize(
        "q_thesis_deg",
        [
            [43.3, -8.92, -33.9, -70, -5.14, 120.3, 7.43],
            [37.6, -8.39, -29.7, -70, -4.30, 120.2, 6.21],
        ],
    )
    def test_the_thesis_solutions_reach_the_same_pose_with_our_fk(self, q_thesis_deg):
        """Its redundant solutions (Tables 5.4, 5.6), printed to 3 digits, give the target pose
        with our DH table: the same kinematics up to the rounding of the printed angles."""
        position_error, rotation_error = K.pose_error(
            K.forward_kinematics(np.deg2rad(q_thesis_deg)), self.T
        )
        assert position_error < 1e-3 and rotation_error < 2e-3


def test_warm_started_path_tracks_without_jumps():
    """Teleoperation: 1 mm steps, each solve seeded with the previous solution."""
    q = np.deg2rad([10, 30, -20, -60, 15, 40, 5])
    T0 = K.forward_kinematics(q)
    solver = S.IKSolver("lm")
    t = np.arange(200) * 1e-3
    for tk in t:
        T = T0.copy()
        T[:3, 3] += 0.02 * np.array(
            [math.sin(2 * math.pi * tk), math.cos(2 * math.pi * tk) - 1.0, 0.0]
        )
        result = solver.solve(T, q)
        assert_solution(result, T)
        assert result.iterations <= 3
        assert np.abs(result.q - q).max() < 0.01
        q = result.q


class TestElbowTarget:
    q_true = np.deg2rad([20, 40, 10, -70, 30, 50, 10])
    T = K.forward_kinematics(q_true)

    def other_arm_configuration(self):
        """Another solution of the same pose, on the self-motion of the arm."""
        result = S.solve(self.T, self.q_true + np.deg2rad([25, 0, -40, 0, 0, 0, 0]), "lm")
        assert_solution(result, self.T)
        assert np.linalg.norm(K.elbow_position(result.q) - K.elbow_position(self.q_true)) > 0.05
        return result.q

    @pytest.mark.parametrize("method", METHODS)
    def test_reachable_elbow_target_is_reached_while_the_pose_holds(self, method):
        elbow_target = K.elbow_position(self.other_arm_configuration())
        result = S.solve(self.T, self.q_true, method, elbow=elbow_target)
        assert_solution(result, self.T)
        assert result.elbow_error < 2e-3
        assert result.elbow_error == pytest.approx(
            np.linalg.norm(K.elbow_position(result.q) - elbow_target)
        )

    @pytest.mark.parametrize("method", METHODS)
    def test_unreachable_elbow_target_pulls_the_elbow_towards_it(self, method):
        elbow_start = K.elbow_position(self.q_true)
        elbow_target = elbow_start + np.array([0.0, 0.3, 0.0])
        result = S.solve(self.T, self.q_true, method, elbow=elbow_target)
        assert_solution(result, self.T)
        assert result.elbow_error < 0.3 - 0.05
        assert np.isnan(S.solve(self.T, self.q_true, method).elbow_error)

    def test_elbow_weight_zero_leaves_the_elbow_alone(self):
        elbow_target = K.elbow_position(self.q_true) + np.array([0.0, 0.3, 0.0])
        result = S.solve(
            self.T, self.q_true, "lm", elbow=elbow_target, weights=S.IKWeights(elbow=0.0)
        )
        np.testing.assert_allclose(result.q, self.q_true, atol=1e-9)


class ThesisReference:
    """Plain numpy transcriptions of the thesis's algorithms (ch. 3), an oracle for the compiled
    searches on cases that never touch a joint limit. Residual e = vec(T_d[:3, :] - T(q)[:3, :]),
    phi = 1/2 e^T e, J = d vec(T[:3, :]) / dq built from the geometric Jacobian."""

    def __init__(self, T_target):
        self.T_target = T_target

    def residual_jacobian(self, q):
        T = K.forward_kinematics(q)
        Jg = K.geometric_jacobian(q)
        e = (self.T_target[:3, :] - T[:3, :]).ravel()
        J = np.empty((3, 4, 7))
        for i in range(7):
            w = Jg[3:, i]
            W = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
            J[:, :3, i] = W @ T[:3, :3]
            J[:, 3, i] = Jg[:3, i]
        return e, J.reshape(12, 7)

    def phi(self, q):
        e, _ = self.residual_jacobian(q)
        return 0.5 * e @ e

    def nr(self, q, iterations):
        for _ in range(iterations):
            e, J = self.residual_jacobian(q)
            q = q + np.linalg.pinv(J) @ e  # eq. 3.1-3.3
        return q

    def lm(self, q, iterations, lam, nu):
        for _ in range(iterations):
            e, J = self.residual_jacobian(q)
            phi = 0.5 * e @ e
            candidate = lam / nu  # eq. 3.9: lambda / nu, then lambda, then lambda nu^w
            while True:
                delta = np.linalg.solve(J.T @ J + candidate**2 * np.eye(7), J.T @ e)  # eq. 3.7
                if self.phi(q + delta) <= phi:
                    q, lam = q + delta, candidate
                    break
                candidate *= nu
        return q

    def bfgs_armijo(self, q, iterations, alpha0, beta, c1):
        H = np.eye(7)
        e, J = self.residual_jacobian(q)
        g = -J.T @ e
        for _ in range(iterations):
            p = -H @ g  # eq. 3.13
            alpha = alpha0
            while self.phi(q + alpha * p) > self.phi(q) + c1 * alpha * g @ p:  # eq. 3.19
                alpha *= beta
            s = alpha * p
            q = q + s
            e, J = self.residual_jacobian(q)
            y = -J.T @ e - g
            g = g + y
            rho = 1.0 / (y @ s)  # eq. 3.15-3.18
            H = (np.eye(7) - rho * np.outer(s, y)) @ H @ (
                np.eye(7) - rho * np.outer(y, s)
            ) + rho * np.outer(s, s)
        return q


@pytest.mark.parametrize(
    "method, overrides",
    [
        ("nr", {}),
        ("lm", {}),
        ("bfgs", {}),
        ("lm", {"lm_lambda0": 0.3, "lm_nu": 3.0}),  # a damping large enough for the rule to matter
    ],
)
def test_iterates_follow_the_thesis_equations(method, overrides):
    """Iterate by iterate, the compiled searches with Table 5.2's parameters take the steps of a
    plain transcription of eq. 3.1-3.19 (far from the limits, where the methods coincide)."""
    q_true = np.deg2rad([30, 50, -20, -60, 40, 50, 10])
    T = K.forward_kinematics(q_true)
    q_seed = q_true + np.deg2rad([8, -6, 7, 5, -9, 6, -4])
    reference = ThesisReference(T)
    thesis = S.IKOptions.thesis(**overrides)
    for iterations in range(1, 5):
        options = S.IKOptions.thesis(
            max_iterations=iterations, stop_at_tolerance=False, **overrides
        )
        q = S.IKSolver(method, options).solve(T, q_seed).q
        if method == "nr":
            expected = reference.nr(q_seed, iterations)
        elif method == "lm":
            expected = reference.lm(q_seed, iterations, thesis.lm_lambda0, thesis.lm_nu)
        else:
            expected = reference.bfgs_armijo(
                q_seed, iterations, thesis.bfgs_alpha0, thesis.bfgs_beta, thesis.bfgs_c1
            )
        np.testing.assert_allclose(
            q, expected, atol=1e-9, err_msg=f"{method} after {iterations} iterations"
        )


@pytest.mark.parametrize("line_search", ["armijo", "wolfe"])
@pytest.mark.parametrize("initial_hessian", ["identity", "gauss_newton"])
def test_bfgs_variants_converge(line_search, initial_hessian):
    options = S.IKOptions(
        bfgs_line_search=line_search,
        bfgs_initial_hessian=initial_hessian,
        max_iterations=500,
        restarts=5,
    )
    for _, q_seed, T in cold_cases(8, seed=16, perturb_deg=20.0):
        assert_solution(S.IKSolver("bfgs", options).solve(T, q_seed), T)


def test_restarts_from_arbitrary_seeds_are_reproducible():
    rng = np.random.default_rng(17)
    solver = S.IKSolver("lm", S.IKOptions(max_iterations=50, restarts=200, time_budget_s=0.5))
    for _ in range(10):
        T = K.forward_kinematics(rng.uniform(MODEL.q_min, MODEL.q_max))
        q_seed = rng.uniform(MODEL.q_min, MODEL.q_max)
        first, second = solver.solve(T, q_seed), solver.solve(T, q_seed)
        assert_solution(first, T)
        np.testing.assert_array_equal(first.q, second.q)


def test_time_budget_ends_restarts():
    T = K.forward_kinematics(np.zeros(7))
    T[:3, 3] = [0.0, 0.0, 2.0]
    # 0.2 s: a loaded machine may hold the first solve off the CPU for tens of ms
    result = S.solve(T, np.zeros(7), "lm", restarts=100000, time_budget_s=0.2)
    assert not result.success and result.reason is S.Reason.TIME_BUDGET
    assert 0 < result.restarts < 100000


def test_result_is_frozen_and_reports_the_method():
    T = K.forward_kinematics(np.full(7, 0.2))
    result = S.solve(T, np.full(7, 0.25), S.Method.BFGS)
    assert result.method is S.Method.BFGS
    with pytest.raises(AttributeError):
        result.success = False


@pytest.mark.parametrize(
    "T_change, q_seed, match",
    [
        (lambda T: T.__setitem__((0, 3), np.nan), np.zeros(7), "finite pose"),
        (lambda T: T.__setitem__((slice(0, 3), 0), 2 * T[:3, 0]), np.zeros(7), "rotation matrix"),
        (lambda T: T.__setitem__((slice(0, 3), 0), -T[:3, 0]), np.zeros(7), "det"),
        (lambda T: None, np.zeros(6), "q_seed"),
        (lambda T: None, np.full(7, np.inf), "q_seed"),
    ],
)
def test_bad_inputs_raise_value_errors(T_change, q_seed, match):
    T = K.forward_kinematics(np.full(7, 0.2))
    T_change(T)
    with pytest.raises(ValueError, match=match):
        S.solve(T, q_seed)


def test_bad_options_raise_value_errors():
    T = K.forward_kinematics(np.full(7, 0.2))
    with pytest.raises(ValueError, match="unknown IK option"):
        S.solve(T, np.zeros(7), max_iters=5)
    with pytest.raises(ValueError, match="method"):
        S.solve(T, np.zeros(7), "gauss")
    with pytest.raises(ValueError, match="max_iterations"):
        S.IKOptions(max_iterations=0)
    with pytest.raises(ValueError, match="lm_nu"):
        S.IKOptions(lm_nu=1.0)
    with pytest.raises(ValueError, match="bfgs_c1"):
        S.IKOptions(bfgs_c1=0.95)
    with pytest.raises(ValueError, match="weight"):
        S.IKWeights(elbow=-1.0)
    with pytest.raises(ValueError, match="elbow"):
        S.solve(T, np.zeros(7), elbow=[0.0, 0.0])


def test_warm_up_solves_with_every_method():
    results = S.warm_up()
    assert {r.method for r in results} == set(S.Method)
    assert all(r.success for r in results)
    assert sum(not math.isnan(r.elbow_error) for r in results) == len(S.Method)


# -------------------------------------------------------------------------------------------------
# Edge cases: far elbow targets, options at their bounds, weights, inputs, line searches, kernels
# -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("distance_m", [1.0, 50.0])
def test_a_far_elbow_target_never_costs_a_reachable_pose(method, distance_m):
    """The elbow pulls at most elbow_max_pull_m per solve, and a failed trade-off falls back to
    the pose alone: with the exact solution as the seed, the pose is always met."""
    rng = np.random.default_rng(21)
    for _ in range(25):
        q = rng.uniform(MODEL.q_min, MODEL.q_max)
        T = K.forward_kinematics(q)
        direction = rng.standard_normal(3)
        elbow_target = K.elbow_position(q) + distance_m * direction / np.linalg.norm(direction)
        result = S.solve(T, q, method, elbow=elbow_target)
        assert_solution(result, T)
        assert (
            result.elbow_error <= np.linalg.norm(K.elbow_position(q) - elbow_target) + 1e-3
        )  # polish slack


def test_nr_elbow_trade_off_does_not_make_the_elbow_worse():
    q = np.array([0.3, 0.5, -0.2, -1.1, 0.4, 0.9, 0.1])
    T = K.forward_kinematics(q)
    elbow_target = K.elbow_position(q) + np.array([0.0, 0.08, 0.0])
    result = S.solve(T, q, "nr", elbow=elbow_target)
    assert_solution(result, T)
    assert result.elbow_error < 0.08


@pytest.mark.timeout(60)
def test_lm_damping_cannot_underflow():
    """A tiny lambda_0 and a large nu: lambda / nu is floored, the search ends."""
    T = K.forward_kinematics(np.array([0.07, 1.89, -2.11, 1.88, -1.12, -0.32, 2.0]))
    result = S.solve(T, np.zeros(7), "lm", lm_lambda0=1e-300, lm_nu=1e3)
    assert MODEL.within_limits(result.q)


def test_no_decrease_ends_the_search_with_a_reason():
    """A stationary, unreachable start (arm straight up, target above it)."""
    T = K.forward_kinematics(np.zeros(7))
    T[:3, 3] = [0.0, 0.0, 2.0]
    assert S.solve(T, np.zeros(7), "lm").reason is S.Reason.STALLED
    assert (
        S.solve(T, np.zeros(7), "bfgs").reason is S.Reason.METHOD_CRITERION
    )  # gradient 0 (eq. 3.12)


def _strided(a):
    return a.copy(order="F") if a.ndim == 2 else np.repeat(a, 2)[::2]


def _read_only(a):
    a = a.copy()
    a.flags.writeable = False
    return a


@pytest.mark.parametrize("make", [_strided, _read_only])
def test_read_only_and_strided_inputs_give_the_same_solution(make):
    q_true, q_seed, T = cold_cases(1, seed=22, perturb_deg=10.0)[0]
    expected = S.solve(T, q_seed, "lm").q
    np.testing.assert_array_equal(S.solve(make(T), make(q_seed), "lm").q, expected)


@pytest.mark.parametrize("scale", [1e-12, 1.0, 1e12])
def test_only_the_ratio_of_the_weights_matters(scale):
    q_true, q_seed, T = cold_cases(1, seed=23, perturb_deg=30.0)[0]
    reference = S.solve(T, q_seed, "lm")
    scaled = S.solve(
        T, q_seed, "lm", weights=S.IKWeights(position=scale, orientation=scale, elbow=0.1 * scale)
    )
    np.testing.assert_array_equal(scaled.q, reference.q)
    assert scaled.success


def test_position_and_orientation_weights_act_on_their_own_errors():
    """Out of reach, the trade-off between the position and the orientation follows the weights."""
    T = K.forward_kinematics(np.deg2rad([20, 40, 10, -70, 30, 50, 10]))
    T[:3, 3] *= 1.4  # beyond the reach of the arm
    seed = np.deg2rad([20, 40, 10, -70, 30, 50, 10])
    heavy_position = S.solve(T, seed, "lm", weights=S.IKWeights(position=100.0, orientation=1.0))
    heavy_orientation = S.solve(
        T, seed, "lm", weights=S.IKWeights(position=1.0, orientation=100.0)
    )
    assert heavy_position.position_error < heavy_orientation.position_error
    assert heavy_position.rotation_error > heavy_orientation.rotation_error


def test_nr_stops_by_its_own_rule():
    """eq. 3.4 ends NR when the pose stops changing (stop_at_tolerance off)."""
    q_true, q_seed, T = cold_cases(1, seed=24, perturb_deg=5.0)[0]
    result = S.solve(T, q_seed, "nr", stop_at_tolerance=False)
    assert result.reason is S.Reason.METHOD_CRITERION and result.iterations < 15
    assert_solution(result, T)


def test_wolfe_line_search_meets_the_strong_wolfe_conditions():
    """_ik_kernels._wolfe on random descent directions, far from the limits: eq. 3.19 and 3.20."""
    from iiwa_ik_node import _ik_kernels as kernels

    solver = S.IKSolver("bfgs")
    model = solver._model_stack.copy()
    model[4], model[5] = -1e9, 1e9  # no limits: the conditions hold exactly
    settings, sqrt_w = solver._settings, solver._sqrt_w_pose
    c1, c2 = settings[kernels.S_BFGS_C1], settings[kernels.S_BFGS_C2]
    rng = np.random.default_rng(25)

    def phi_and_gradient(q, T):
        residual, jacobian = np.empty(15), np.empty((15, 7))
        phi = kernels.evaluate(
            q,
            *model[:4],
            T,
            np.zeros(3),
            sqrt_w[0],
            sqrt_w[1],
            0.0,
            np.empty((8, 4, 4)),
            residual,
            jacobian,
            np.empty(3),
        )
        return phi, -jacobian.T @ residual

    for _ in range(200):
        q_true = rng.uniform(MODEL.q_min, MODEL.q_max) * 0.5
        T = K.forward_kinematics(q_true)
        q = q_true + rng.uniform(-0.8, 0.8, 7)
        phi0, g = phi_and_gradient(q, T)
        p = -g * rng.uniform(0.1, 50.0)
        slope = g @ p
        problem = (model, T, np.zeros(3), sqrt_w, np.empty((8, 4, 4)))
        trial = (np.empty(7), np.empty(15), np.empty((15, 7)), np.empty(3), np.empty(7))
        alpha = kernels._wolfe(q, p, phi0, slope, math.inf, settings, problem, trial, np.empty(2))
        assert alpha > 0.0
        phi_alpha, g_alpha = phi_and_gradient(q + alpha * p, T)
        assert phi_alpha <= phi0 + c1 * alpha * slope
        assert abs(g_alpha @ p) <= -c2 * slope


def test_kernel_residual_jacobian_matches_finite_differences():
    """The 15x7 model Jacobian of the weighted residual, elbow rows included."""
    from iiwa_ik_node import _ik_kernels as kernels

    m = MODEL
    rng = np.random.default_rng(26)
    sqrt_w = (1.3, 0.7, 0.4)

    def residual(q, T, elbow):
        r, J = np.empty(15), np.empty((15, 7))
        kernels.evaluate(
            q,
            m.a,
            m.cos_alpha,
            m.sin_alpha,
            m.d,
            T,
            elbow,
            *sqrt_w,
            np.empty((8, 4, 4)),
            r,
            J,
            np.empty(3),
        )
        return r, J

    h = 1e-6
    for _ in range(20):
        q = rng.uniform(m.q_min, m.q_max)
        T = K.forward_kinematics(rng.uniform(m.q_min, m.q_max))
        elbow = rng.uniform(-0.5, 0.5, 3)
        _, J = residual(q, T, elbow)
        # r = sqrt(W) (target - model): the model Jacobian is -dr/dq
        numeric = np.column_stack(
            [
                -(residual(q + h * e, T, elbow)[0] - residual(q - h * e, T, elbow)[0]) / (2 * h)
                for e in np.eye(7)
            ]
        )
        np.testing.assert_allclose(J, numeric, atol=1e-8)


@pytest.mark.parametrize(
    "options, match",
    [
        (dict(lm_nu=1e300), "lm_nu"),
        (dict(lm_lambda0=1e5), "lm_lambda_max"),
        (dict(lm_lambda_max=1e-7), "lm_lambda_max"),
        (dict(restart_seed=-1), "restart_seed"),
        (dict(restart_seed=1.5), "restart_seed"),
        (dict(max_iterations=10**10), "max_iterations"),
        (dict(max_iterations=True), "max_iterations"),
        (dict(elbow_max_pull_m=0.0), "elbow_max_pull_m"),
    ],
)
def test_option_values_out_of_range_are_refused(options, match):
    with pytest.raises(ValueError, match=match):
        S.IKOptions(**options)


def test_numpy_numbers_are_accepted_as_options_and_weights():
    assert S.IKOptions(max_iterations=np.int64(50)).max_iterations == 50
    assert S.IKWeights(position=np.float32(2.0)).position == 2.0


def test_a_pose_with_a_wrong_bottom_row_or_far_away_is_refused():
    T = K.forward_kinematics(np.full(7, 0.2))
    T[3] = [7, 7, 7, 7]
    with pytest.raises(ValueError, match="bottom row"):
        S.solve(T, np.zeros(7))
    T = K.forward_kinematics(np.full(7, 0.2))
    T[0, 3] = 1e200
    with pytest.raises(ValueError, match="position within"):
        S.solve(T, np.zeros(7))


def test_result_arrays_are_read_only():
    result = S.solve(K.forward_kinematics(np.full(7, 0.2)), np.full(7, 0.25))
    with pytest.raises(ValueError):
        result.q[0] = 1.0


@pytest.mark.parametrize("method", METHODS)
def test_a_stall_window_ends_searches_for_unreachable_targets(method):
    """What a warm-started loop wants: an unreachable target costs a few iterations only."""
    q = np.deg2rad([10, 30, -20, -60, 15, 40, 5])
    T = K.forward_kinematics(q)
    T[:3, 3] *= 1.5
    without = S.solve(T, q, method, max_iterations=200, stall_window=0)
    with_window = S.solve(T, q, method, max_iterations=200, stall_window=10)
    assert not with_window.success and with_window.iterations < 60
    assert with_window.iterations <= without.iterations
    assert with_window.position_error < 1.01 * without.position_error  # about as near as it gets
