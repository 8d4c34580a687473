"""IK solvers: round trips, joint limits, the thesis's sample case, elbow targets, validation."""
import dataclasses
import math

import numpy as np
import pytest

from iiwa_ik_node import kinematics as K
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
    assert position_error < tol and rotation_error < tol, (result.reason, position_error, rotation_error)
    assert MODEL.within_limits(result.q)
    assert result.success
    assert result.position_error == pytest.approx(position_error, abs=1e-12)
    assert result.rotation_error == pytest.approx(rotation_error, abs=1e-9)


@pytest.mark.parametrize("method", METHODS)
def test_fk_ik_fk_round_trips(method):
    solver = S.IKSolver(method, S.IKOptions(restarts=20))
    for q_true, q_seed, T in cold_cases(40, seed=11):
        assert_solution(solver.solve(T, q_seed), T)


@pytest.mark.parametrize("method", METHODS)
def test_round_trips_from_small_errors_need_few_iterations(method):
    """Within a degree, every method converges in one local search, fast."""
    for q_true, q_seed, T in cold_cases(30, seed=12, perturb_deg=1.0):
        result = S.solve(T, q_seed, method)
        assert_solution(result, T)
        assert result.restarts == 0 and result.iterations <= {"nr": 8, "lm": 8, "bfgs": 15}[method]


def test_success_flag_agrees_with_an_independent_check():
    """Single local searches from +-45 deg: some fail, and the flag must say which."""
    successes = 0
    for method in METHODS:
        for q_true, q_seed, T in cold_cases(30, seed=13):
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
        T = K.forward_kinematics(rng.uniform(K.IIWA14.q_min, K.IIWA14.q_max))  # may need the margin
        if k % 3 == 0:
            T[:3, 3] = rng.uniform(-2.0, 2.0, 3)  # mostly out of reach
        q_seed = rng.uniform(-4.0, 4.0, 7) if k % 2 else np.where(rng.random(7) < 0.5, model.q_min, model.q_max)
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
        result = S.IKSolver(method, S.IKOptions.thesis(max_iterations=max_iterations)).solve(self.T, self.q_seed)
        assert_solution(result, self.T)

    @pytest.mark.parametrize("q_thesis_deg", [[43.3, -8.92, -33.9, -70, -5.14, 120.3, 7.43],
                                              [37.6, -8.39, -29.7, -70, -4.30, 120.2, 6.21]])
    def test_the_thesis_solutions_reach_the_same_pose_with_our_fk(self, q_thesis_deg):
        """Its redundant solutions (Tables 5.4, 5.6), printed to 3 digits, give the target pose
        with our DH table: the same kinematics up to the rounding of the printed angles."""
        position_error, rotation_error = K.pose_error(K.forward_kinematics(np.deg2rad(q_thesis_deg)), self.T)
        assert position_error < 1e-3 and rotation_error < 2e-3


def test_warm_started_path_tracks_without_jumps():
    """Teleoperation: 1 mm steps, each solve seeded with the previous solution."""
    q = np.deg2rad([10, 30, -20, -60, 15, 40, 5])
    T0 = K.forward_kinematics(q)
    solver = S.IKSolver("lm")
    t = np.arange(200) * 1e-3
    for k, tk in enumerate(t):
        T = T0.copy()
        T[:3, 3] += 0.02 * np.array([math.sin(2 * math.pi * tk), math.cos(2 * math.pi * tk) - 1.0, 0.0])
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
        assert result.elbow_error == pytest.approx(np.linalg.norm(K.elbow_position(result.q) - elbow_target))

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
        result = S.solve(self.T, self.q_true, "lm", elbow=elbow_target, weights=S.IKWeights(elbow=0.0))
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
                delta = np.linalg.solve(J.T @ J + candidate ** 2 * np.eye(7), J.T @ e)  # eq. 3.7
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
            H = (np.eye(7) - rho * np.outer(s, y)) @ H @ (np.eye(7) - rho * np.outer(y, s)) + rho * np.outer(s, s)
        return q


@pytest.mark.parametrize("method, overrides", [
    ("nr", {}), ("lm", {}), ("bfgs", {}),
    ("lm", {"lm_lambda0": 0.3, "lm_nu": 3.0}),  # a damping large enough for the rule to matter
])
def test_iterates_follow_the_thesis_equations(method, overrides):
    """Iterate by iterate, the compiled searches with Table 5.2's parameters take the steps of a
    plain transcription of eq. 3.1-3.19 (far from the limits, where the methods coincide)."""
    q_true = np.deg2rad([30, 50, -20, -60, 40, 50, 10])
    T = K.forward_kinematics(q_true)
    q_seed = q_true + np.deg2rad([8, -6, 7, 5, -9, 6, -4])
    reference = ThesisReference(T)
    thesis = S.IKOptions.thesis(**overrides)
    for iterations in range(1, 5):
        options = S.IKOptions.thesis(max_iterations=iterations, stop_at_tolerance=False, **overrides)
        q = S.IKSolver(method, options).solve(T, q_seed).q
        if method == "nr":
            expected = reference.nr(q_seed, iterations)
        elif method == "lm":
            expected = reference.lm(q_seed, iterations, thesis.lm_lambda0, thesis.lm_nu)
        else:
            expected = reference.bfgs_armijo(q_seed, iterations, thesis.bfgs_alpha0, thesis.bfgs_beta, thesis.bfgs_c1)
        np.testing.assert_allclose(q, expected, atol=1e-9, err_msg=f"{method} after {iterations} iterations")


@pytest.mark.parametrize("line_search", ["armijo", "wolfe"])
@pytest.mark.parametrize("initial_hessian", ["identity", "gauss_newton"])
def test_bfgs_variants_converge(line_search, initial_hessian):
    options = S.IKOptions(bfgs_line_search=line_search, bfgs_initial_hessian=initial_hessian,
                          max_iterations=500, restarts=5)
    for q_true, q_seed, T in cold_cases(8, seed=16, perturb_deg=20.0):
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
    result = S.solve(T, np.zeros(7), "lm", restarts=100000, time_budget_s=0.02)
    assert not result.success and result.reason is S.Reason.TIME_BUDGET
    assert 0 < result.restarts < 100000


def test_result_is_frozen_and_reports_the_method():
    T = K.forward_kinematics(np.full(7, 0.2))
    result = S.solve(T, np.full(7, 0.25), S.Method.BFGS)
    assert result.method is S.Method.BFGS
    with pytest.raises(dataclasses.FrozenInstanceError):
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
