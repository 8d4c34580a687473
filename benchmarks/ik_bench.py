#!/usr/bin/env python3
"""IK benchmark of the project's solvers (NR, LM, BFGS) beside the thesis and peer solvers.

Sections (all on the same cases, generated from ``--seed`` by ``ik_cases.py``):

1. The thesis's experiment (ch. 5, Table 5.3): random targets within the limits, +-45 deg initial
   error; success, time, iterations, position and orientation RSS, mean / stdev, for our default
   options, ``IKOptions.thesis()`` (Table 5.2) and Table 5.2 with the thesis's own stop rules only.
2. Teleoperation: a 1000-step warm-started path of ~1.5 mm band-limited offsets at 1 kHz.
3. Cold targets: single search and with random restarts.
4. Arbitrary seeds: q0 uniform in the limits, restarts within a 5 ms budget.
5. Targets check, and the cost of the kinematics kernels (numpy vs numba).

Success is always re-checked with the project's FK (position < 1e-6 m, rotation < 1e-6 rad,
inside the limits with 1e-9 rad slack); a solver's own flag is recorded but never trusted.
Timing: ``time.perf_counter`` around each solve call, gc disabled while timing, warm-up solves
first, single-threaded BLAS. Peers: scipy ``least_squares`` trf always; roboticstoolbox-python
``ik_LM`` and TRAC-IK (``pytracik``) when installed (``make bench-peers``).

    python benchmarks/ik_bench.py                 # full run (a few minutes on 2 cores)
    python benchmarks/ik_bench.py --quick         # smoke run
    python benchmarks/ik_bench.py --peers scipy --json results.json
"""

from __future__ import annotations

import os

# single-threaded BLAS before numpy is imported: tiny matrices, threads only add noise
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import abc  # noqa: E402
import argparse  # noqa: E402
import datetime as _dt  # noqa: E402
import gc  # noqa: E402
import importlib.metadata as _md  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from dataclasses import asdict, dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))
try:
    import iiwa_ik_node  # noqa: F401
except ImportError:  # not installed into the interpreter: use the source tree
    sys.path.insert(0, str(REPO / "iiwa_ik_node"))

import ik_cases as cases_mod  # noqa: E402

from iiwa_common.kinematics import (  # noqa: E402
    IIWA14,
    forward_kinematics,
    geometric_jacobian,
    pose_error,
)
from iiwa_ik_node.solvers import IKOptions, IKSolver  # noqa: E402

POS_TOL, ROT_TOL, LIMIT_SLACK, JUMP_RAD = (
    cases_mod.POS_TOL,
    cases_mod.ROT_TOL,
    cases_mod.LIMIT_SLACK,
    cases_mod.JUMP_RAD,
)
N_WARMUP = 10  # warm-up solves per case family before timing a solver
FK_AGREEMENT_TOL = 1e-9  # max |T_peer - T_ours| element-wise; a peer that disagrees is dropped
N_FK_CHECK = 200
METHODS = ("nr", "lm", "bfgs")

# Thesis Table 5.3 (MATLAB, 100 random targets within the limits, +-45 deg initial error): mean,
# stdev
THESIS_TABLE_5_3 = {
    "nr": dict(
        time_ms=(5.48, 4.11),
        pos_rss=(1.1e-29, 8.0e-29),
        rot_rss=(2.4e-28, 1.6e-27),
        iterations=(11.1, 8.8),
    ),
    "lm": dict(
        time_ms=(9.98, 10.8),
        pos_rss=(1.7e-22, 9.3e-22),
        rot_rss=(7.6e-22, 2.8e-21),
        iterations=(11.3, 10.2),
    ),
    "bfgs": dict(
        time_ms=(40.1, 11.6),
        pos_rss=(6.6e-26, 2.0e-25),
        rot_rss=(2.4e-26, 4.6e-26),
        iterations=(32.1, 8.1),
    ),
}

# targets of the issue
TARGET_WARM_RATIO = 1.0  # warm LM median <= 1.0 x rtb ik_LM median
TARGET_WARM_P99_US = 100.0
TARGET_COLD_SUCCESS = 1.0  # cold LM and BFGS (with restarts)
TARGET_ARBITRARY = 0.999  # arbitrary seeds with restarts, within the budget


SOLVER_SOURCES = tuple(
    f"iiwa_ik_node/iiwa_ik_node/{f}" for f in ("kinematics.py", "solvers.py", "_ik_kernels.py")
)


def git_revision():
    """Short commit of the working tree (+ '-dirty' if the solver sources differ), or None."""
    import subprocess

    try:
        rev = subprocess.run(
            ["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(REPO), "status", "--porcelain", "--", *SOLVER_SOURCES],
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return (rev + ("-dirty" if dirty else "")) if rev else None


def pkg_version(name: str):
    try:
        return _md.version(name)
    except _md.PackageNotFoundError:
        return None


# ==============================================================================================
# Verification (our FK, never the solver's flag) and the thesis's RSS
# ==============================================================================================
def verify(q, T):
    """(success, position error, rotation error, within limits) of ``q`` for target ``T``."""
    if q is None or q.shape != (7,) or not np.all(np.isfinite(q)):
        return False, math.inf, math.inf, False
    dp, dr = pose_error(forward_kinematics(q), T)
    lim = IIWA14.within_limits(q, LIMIT_SLACK)
    return bool(dp < POS_TOL and dr < ROT_TOL and lim), dp, dr, lim


def rss(q, T):
    """Thesis residual sums of squares at ``q``: e = T_target[:3, :] - T(q)[:3, :] (eq. 3.2);
    position RSS = sum of the 3 squared position entries [m^2], orientation RSS = sum of the 9
    squared rotation-matrix entries [-]."""
    e = T[:3, :] - forward_kinematics(q)[:3, :]
    return float(np.sum(e[:, 3] ** 2)), float(np.sum(e[:, :3] ** 2))


# ==============================================================================================
# Solvers under test: ours and the peers, all as solve(T, q0) -> (q, reported_success, iterations)
# ==============================================================================================
class Unavailable(Exception):
    pass


class Adapter(abc.ABC):
    name = "?"
    package: str | None = None
    own_fk = False  # True if the solver has its own FK (checked against ours)
    settings: dict = {}
    budget_s: float | None = None  # wall-time budget of one solve, if the solver has one

    def setup(self):  # noqa: B027 - an optional hook: most adapters need no set-up
        pass

    def fk(self, q):
        return None

    @abc.abstractmethod
    def solve(self, T, q0):
        """(q, success, iterations) for target T from seed q0."""

    def last_reason(self):
        return None


class Ours(Adapter):
    package = "iiwa_ik_node"

    def __init__(self, method: str, options: IKOptions, label: str):
        self.method = method
        self.options = options
        self.label = label
        self.name = f"ours {method} {label}".strip()
        self.settings = {
            k: (v.value if hasattr(v, "value") else v) for k, v in asdict(options).items()
        }
        self.solver = IKSolver(method, options)
        self.budget_s = options.time_budget_s
        self._last = None

    def solve(self, T, q0):
        r = self.solver.solve(T, q0)
        self._last = r
        return r.q, r.success, r.iterations

    def last_reason(self):
        r = self._last
        return None if r is None else (r.reason.value, r.restarts)


SQRT8 = 2.0 * math.sqrt(2.0)


def residual12_meets_criterion(r) -> bool:
    """Shared stop rule on r = [p - p*, vec(R - R*)]: |R - R*|_F = 2 sqrt(2) sin(angle / 2)."""
    if math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2]) >= POS_TOL:
        return False
    return 2.0 * math.asin(min(1.0, float(np.linalg.norm(r[3:12])) / SQRT8)) < ROT_TOL


def _stop_on_residual(intermediate_result):
    if residual12_meets_criterion(intermediate_result.fun):
        raise StopIteration


class Residual12:
    """r(q) = [p - p*, vec(R - R*)] with its exact Jacobian, on the numpy reference model."""

    def __init__(self, kin, T_target):
        self.kin = kin
        self.pt = T_target[:3, 3].copy()
        self.Rt = T_target[:3, :3].copy()
        self._q = None

    def _eval(self, q):
        if self._q is not None and np.array_equal(q, self._q):
            return
        F = self.kin.fk_frames(q)
        T = F[-1]
        p, R = T[:3, 3], T[:3, :3]
        r = np.empty(12)
        r[:3] = p - self.pt
        r[3:] = (R - self.Rt).ravel()
        Z, origins = F[:7, :3, 2], F[:7, :3, 3]
        J = np.empty((12, 7))
        J[:3] = self.kin.cross_T(Z, p - origins)
        for c in range(3):  # d R / d q_i = [z_i]x R; row-major vec puts (r, c) at 3 r + c
            J[3 + c : 12 : 3] = self.kin.cross_T(Z, R[:, c])
        self._q, self._r, self._J = q.copy(), r, J

    def r(self, q):
        self._eval(q)
        return self._r

    def J(self, q):
        self._eval(q)
        return self._J


class ScipyTRF(Adapter):
    name = "scipy least_squares trf"
    package = "scipy"
    settings = dict(
        method="trf",
        bounds="joint limits",
        jac="analytic (numpy FK)",
        ftol=1e-12,
        xtol=1e-12,
        gtol=1e-12,
        callback="stop at the shared criterion",
    )

    def setup(self):
        import scipy.optimize as so

        self.so = so
        self.kin = cases_mod.NumpyKinematics()

    def solve(self, T, q0):
        res_ = Residual12(self.kin, T)
        x0 = np.clip(
            q0, self.kin.lo + 1e-9, self.kin.hi - 1e-9
        )  # trf wants a strictly feasible x0
        res = self.so.least_squares(
            res_.r,
            x0,
            jac=res_.J,
            method="trf",
            bounds=(self.kin.lo, self.kin.hi),
            ftol=1e-12,
            xtol=1e-12,
            gtol=1e-12,
            callback=_stop_on_residual,
        )
        return res.x, bool(res.success or res.status == -2), int(res.njev or 0)


class _Rtb(Adapter):
    package = "roboticstoolbox-python"
    own_fk = True
    TOL_E = 0.5 * 1e-6**2  # rtb's tol bounds E = 1/2 e^T e, e = [dp, angle-axis]: |e| < 1e-6
    slimit = 100

    def setup(self):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                import roboticstoolbox as rtb
        except Exception as ex:
            raise Unavailable(f"import roboticstoolbox failed: {ex!r}") from ex
        m = IIWA14
        self.robot = rtb.DHRobot(
            [
                rtb.RevoluteDH(
                    d=float(m.d[i]),
                    a=float(m.a[i]),
                    alpha=float(m.alpha[i]),
                    qlim=[float(m.q_min[i]), float(m.q_max[i])],
                )
                for i in range(7)
            ],
            name="iiwa14_dh",
        )
        self.ets = (
            self.robot.ets()
        )  # built once: DHRobot.ik_LM rebuilds it on every call (~1.7 ms)

    def fk(self, q):
        return self.ets.eval(q)

    def solve(self, T, q0):
        sol = self.ets.ik_LM(T, q0=q0, tol=self.TOL_E, slimit=self.slimit, joint_limits=True)
        return np.asarray(sol.q, dtype=float), bool(sol.success), int(sol.iterations)


class RtbLM(_Rtb):
    name = "rtb ik_LM"
    settings = dict(
        api="robot.ets().ik_LM",
        method="chan",
        k=1.0,
        ilimit=30,
        slimit=100,
        tol=_Rtb.TOL_E,
        joint_limits=True,
        note="restarts are not seeded (not reproducible)",
    )


class RtbLMLocal(_Rtb):
    name = "rtb ik_LM slimit=1"
    slimit = 1
    settings = dict(RtbLM.settings, slimit=1, note="single search from q0")


def quat_from_matrix(R):
    """(w, x, y, z) unit quaternion, Shepperd's method."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = (
            0.25 * s,
            (R[2, 1] - R[1, 2]) / s,
            (R[0, 2] - R[2, 0]) / s,
            (R[1, 0] - R[0, 1]) / s,
        )
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        w, x, y, z = (
            (R[2, 1] - R[1, 2]) / s,
            0.25 * s,
            (R[0, 1] + R[1, 0]) / s,
            (R[0, 2] + R[2, 0]) / s,
        )
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        w, x, y, z = (
            (R[0, 2] - R[2, 0]) / s,
            (R[0, 1] + R[1, 0]) / s,
            0.25 * s,
            (R[1, 2] + R[2, 1]) / s,
        )
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        w, x, y, z = (
            (R[1, 0] - R[0, 1]) / s,
            (R[0, 2] + R[2, 0]) / s,
            (R[1, 2] + R[2, 1]) / s,
            0.25 * s,
        )
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return w / n, x / n, y / n, z / n


def dh_urdf(limit_margin: float = 0.0) -> str:
    """URDF of the DH chain, limits shrunk.

    Joint i's origin is Tz(d_{i-1}) Tx(a_{i-1}) Rx(alpha_{i-1}).
    """
    m = IIWA14
    links = "".join(f'  <link name="link{i}"/>\n' for i in range(8)) + '  <link name="tool"/>\n'
    joints = []
    prev = (0.0, 0.0, 0.0)
    for i in range(7):
        a, al, d = prev
        joints.append(
            f'  <joint name="j{i + 1}" type="revolute">\n'
            f'    <parent link="link{i}"/><child link="link{i + 1}"/>\n'
            f'    <origin xyz="{float(a)!r} 0 {float(d)!r}" rpy="{float(al)!r} 0 0"/>\n'
            f'    <axis xyz="0 0 1"/>\n'
            f'    <limit lower="{float(m.q_min[i] + limit_margin)!r}" '
            f'upper="{float(m.q_max[i] - limit_margin)!r}" '
            'effort="100" velocity="2"/>\n'
            f"  </joint>\n"
        )
        prev = (m.a[i], m.alpha[i], m.d[i])
    a, al, d = prev
    joints.append(
        '  <joint name="flange" type="fixed">\n    <parent link="link7"/><child link="tool"/>\n'
        f'    <origin xyz="{float(a)!r} 0 {float(d)!r}" rpy="{float(al)!r} 0 0"/>\n  </joint>\n'
    )
    return (
        '<?xml version="1.0"?>\n<robot name="iiwa14_dh">\n'
        + links
        + "".join(joints)
        + "</robot>\n"
    )


class TracIK(Adapter):
    name = "trac-ik"
    package = "pytracik"
    own_fk = True
    budget_s = 0.005
    settings = dict(
        solve_type="Speed",
        eps=5e-7,
        timeout_s=0.005,
        urdf_limit_margin_rad=1e-6,
        note="2 threads (KDL NR + NLopt SQP); limits stored in single precision, hence the margin",
    )

    def setup(self):
        try:
            import pytracik
        except Exception as ex:
            raise Unavailable(f"import pytracik failed: {ex!r}") from ex
        self.pt = pytracik
        s = self.settings
        self.solver = pytracik.TRAC_IK(
            "link0",
            "tool",
            dh_urdf(s["urdf_limit_margin_rad"]),
            s["timeout_s"],
            s["eps"],
            pytracik.SolveType.Speed,
        )
        if pytracik.get_num_joints(self.solver) != 7:
            raise Unavailable("TRAC-IK chain does not have 7 joints")

    def fk(self, q):
        return np.asarray(self.pt.fk(self.solver, np.asarray(q, dtype=float)), dtype=float)

    def solve(self, T, q0):
        w, x, y, z = quat_from_matrix(T)
        r = self.pt.ik(
            self.solver, np.asarray(q0, dtype=float), T[0, 3], T[1, 3], T[2, 3], x, y, z, w
        )
        ok = r[0] >= 0
        return (np.asarray(r[1:], dtype=float) if ok else np.array(q0, dtype=float)), bool(ok), -1


PEER_GROUPS = {"scipy": [ScipyTRF], "rtb": [RtbLM, RtbLMLocal], "tracik": [TracIK]}


# ==============================================================================================
# Runners
# ==============================================================================================
@dataclass
class Run:
    """Per-solve records of one solver on one case set."""

    name: str
    times: list = field(default_factory=list)  # s
    ok: list = field(default_factory=list)  # verified with our FK
    reported: list = field(default_factory=list)  # the solver's own flag
    iters: list = field(default_factory=list)
    dps: list = field(default_factory=list)
    drs: list = field(default_factory=list)
    limits_ok: list = field(default_factory=list)
    pos_rss: list = field(default_factory=list)
    rot_rss: list = field(default_factory=list)
    reasons: list = field(default_factory=list)
    steps: list = field(default_factory=list)  # warm: max |dq| per step

    def record(self, dt, q, T, s, it, reason, with_rss=False):
        good, dp, dr, lim = verify(q, T)
        self.times.append(dt), self.ok.append(good), self.reported.append(s), self.iters.append(it)
        (
            self.dps.append(dp),
            self.drs.append(dr),
            self.limits_ok.append(lim),
            self.reasons.append(reason),
        )
        if with_rss:
            pr, rr = (
                rss(q, T) if q is not None and np.all(np.isfinite(q)) else (math.inf, math.inf)
            )
            self.pos_rss.append(pr), self.rot_rss.append(rr)
        return good

    # -- summaries --------------------------------------------------------------------------------
    def us(self):
        return np.asarray(self.times) * 1e6

    def success_rate(self, budget_s=None):
        ok = np.asarray(self.ok, dtype=bool)
        if budget_s is not None:
            ok &= np.asarray(self.times) <= budget_s
        return float(ok.mean()) if len(ok) else math.nan

    def failures(self, budget_s=None):
        """Case indices that failed (accuracy, limits, or over the budget)."""
        out = []
        for i, (good, t) in enumerate(zip(self.ok, self.times, strict=True)):
            if not good or (budget_s is not None and t > budget_s):
                out.append(i)
        return out

    def summary(self, budget_s=None):
        t = self.us()
        its = [i for i in self.iters if i is not None and i >= 0]
        fails = dict(accuracy=0, limits=0, over_budget=0)
        for good, lim, tt in zip(self.ok, self.limits_ok, self.times, strict=True):
            if not good:
                fails["limits" if not lim else "accuracy"] += 1
            elif budget_s is not None and tt > budget_s:
                fails["over_budget"] += 1
        rep = [bool(x) for x in self.reported if x is not None]
        out = dict(
            n=len(t),
            success_rate=self.success_rate(),
            n_success=int(np.sum(self.ok)),
            median_us=float(np.median(t)),
            p99_us=float(np.percentile(t, 99)),
            mean_us=float(np.mean(t)),
            max_us=float(np.max(t)),
            mean_iters=float(np.mean(its)) if its else None,
            self_reported_success_rate=float(np.mean(rep)) if rep else None,
            failures=fails,
            n_failed=len(self.failures(budget_s)),
            failed_cases=self.failures(budget_s)[:50],
        )
        if budget_s is not None:
            out["budget_s"] = budget_s
            out["success_within_budget"] = self.success_rate(budget_s)
        if self.steps:
            st = np.asarray(self.steps)
            out["jumps"] = int(np.sum(st > JUMP_RAD))
            out["max_joint_step_rad"] = float(st.max())
        if any(r is not None for r in self.reasons):
            counts = {}
            for r, good in zip(self.reasons, self.ok, strict=True):
                if r is not None and not good:
                    counts[r[0]] = counts.get(r[0], 0) + 1
            out["failure_reasons"] = counts
            rs = [r[1] for r in self.reasons if r is not None]
            out["mean_restarts"] = float(np.mean(rs)) if rs else None
            out["max_restarts"] = int(np.max(rs)) if rs else None
        return out


def _call(adapter, T, q0):
    try:
        return adapter.solve(T, q0)
    except Exception:  # a crashing peer counts as a failure
        return None, False, None


def warm_up(adapter, warm_cases, path):
    for c in warm_cases[:N_WARMUP]:
        _call(adapter, c.T, c.q0.copy())
    q = path.q_start.copy()
    for T in path.targets[:N_WARMUP]:
        out = _call(adapter, T, q.copy())[0]
        q = IIWA14.clip(out) if out is not None else path.q_start.copy()


def run_set(adapter, targets, seeds, with_rss=False):
    """Timed solves of (targets[i], seeds[i]), each from its own seed."""
    run = Run(adapter.name)
    gc.collect()
    gc.disable()
    try:
        for T, q0 in zip(targets, seeds, strict=True):
            q0 = np.array(q0, dtype=float)
            t0 = time.perf_counter()
            q, s, it = _call(adapter, T, q0)
            dt = time.perf_counter() - t0
            q = None if q is None else np.asarray(q, dtype=float).reshape(-1)
            run.record(dt, q, T, s, it, adapter.last_reason(), with_rss)
    finally:
        gc.enable()
    return run


def run_warm(adapter, path):
    """The teleoperation path: each solve warm-started from the previous solution (clipped)."""
    run = Run(adapter.name)
    q_prev = path.q_start.copy()
    gc.collect()
    gc.disable()
    try:
        for T in path.targets:
            q0 = q_prev.copy()
            t0 = time.perf_counter()
            q, s, it = _call(adapter, T, q0)
            dt = time.perf_counter() - t0
            q = None if q is None else np.asarray(q, dtype=float).reshape(-1)
            run.record(dt, q, T, s, it, adapter.last_reason())
            if q is not None and q.shape == (7,) and np.all(np.isfinite(q)):
                run.steps.append(float(np.abs(q - q_prev).max()))
                q_prev = IIWA14.clip(q)
            else:
                run.steps.append(0.0)
    finally:
        gc.enable()
    return run


def fk_agreement(adapter, qs):
    worst = 0.0
    for q in qs:
        worst = max(
            worst,
            float(np.abs(np.asarray(adapter.fk(q), dtype=float) - forward_kinematics(q)).max()),
        )
    return worst


# ==============================================================================================
# Kernel costs ("Why numba")
# ==============================================================================================
def _per_call_us(fn, args_list, repeats=5):
    """Median over ``repeats`` of the mean per-call time [us] over ``args_list``."""
    for a in args_list[:20]:
        fn(*a)
    res = []
    gc.collect()
    gc.disable()
    try:
        for _ in range(repeats):
            t0 = time.perf_counter()
            for a in args_list:
                fn(*a)
            res.append((time.perf_counter() - t0) / len(args_list) * 1e6)
    finally:
        gc.enable()
    return statistics.median(res)


def kernel_costs(seed, n=2000):
    kin = cases_mod.NumpyKinematics()
    qs = [(q,) for q in cases_mod.random_configurations(seed + 1, n)]
    rng = np.random.default_rng([seed, 5])
    systems = []
    for _ in range(n):
        M = rng.standard_normal((7, 7))
        systems.append((M @ M.T + 1e-3 * np.eye(7), rng.standard_normal(7)))

    def numba_fk_jac(q):
        return forward_kinematics(q), geometric_jacobian(q)

    res12 = Residual12(kin, forward_kinematics(np.zeros(7)))
    # the compiled kernels themselves, on preallocated buffers (no Python wrapper around them)
    from iiwa_common.kinematics import frames_kernel, geometric_jacobian_kernel
    from iiwa_ik_node import _ik_kernels as kernels

    m = IIWA14
    frames, jac6 = np.empty((8, 4, 4)), np.empty((6, 7))
    residual, jac15, errors = np.empty(kernels.N_ROWS), np.empty((kernels.N_ROWS, 7)), np.empty(3)
    T_t, elbow_t = forward_kinematics(np.zeros(7)), np.zeros(3)

    def raw_fk_jac(q):
        frames_kernel(q, m.a, m.cos_alpha, m.sin_alpha, m.d, frames)
        geometric_jacobian_kernel(frames, jac6)

    def raw_evaluate(q):
        kernels.evaluate(
            q,
            m.a,
            m.cos_alpha,
            m.sin_alpha,
            m.d,
            T_t,
            elbow_t,
            1.0,
            1.0,
            0.0,
            frames,
            residual,
            jac15,
            errors,
        )

    out = dict(
        numpy_fk_jacobian_us=_per_call_us(kin.jacobian, qs),
        numpy_residual12_jacobian_us=_per_call_us(
            lambda q: (res12.__setattr__("_q", None), res12.J(q)), qs
        ),
        numpy_solve7_us=_per_call_us(np.linalg.solve, systems),
        numba_fk_us=_per_call_us(forward_kinematics, qs),
        numba_jacobian_us=_per_call_us(geometric_jacobian, qs),
        numba_fk_plus_jacobian_us=_per_call_us(numba_fk_jac, qs),
        numba_raw_fk_jacobian_us=_per_call_us(raw_fk_jac, qs),
        numba_raw_evaluate_us=_per_call_us(raw_evaluate, qs),
    )
    # a warm solve evaluates FK + Jacobian at least twice (start, after the step) and solves once
    out["numpy_warm_solve_floor_us"] = 2 * out["numpy_fk_jacobian_us"] + out["numpy_solve7_us"]
    return out


# ==============================================================================================
# Markdown
# ==============================================================================================
def _f(x, nd=0):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x:.{nd}f}"


def _pct(x):
    return "n/a" if x is None or not math.isfinite(x) else f"{100 * x:.1f}%"


def _ratio(x, base):
    if x is None or base is None or not base:
        return "n/a"
    return f"{x / base:.2f}x"


def _mean_sd(values):
    v = np.asarray([x for x in values if math.isfinite(x)], dtype=float)
    if len(v) == 0:
        return math.nan, math.nan
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0


def thesis_table(thesis_runs):
    head = (
        "| method | options | success | time (ms) mean / sd | iterations mean / sd "
        "| position RSS mean / sd | orientation RSS mean / sd |\n"
        "|---|---|---:|---:|---:|---:|---:|\n"
    )
    rows = []
    stats = {}
    for method in METHODS:
        for label, run in thesis_runs[method]:
            ok = np.asarray(run.ok, dtype=bool)
            t = _mean_sd(np.asarray(run.times) * 1e3)
            it = _mean_sd([float(i) for i in run.iters])
            pr = _mean_sd([x for x, g in zip(run.pos_rss, ok, strict=True) if g])
            rr = _mean_sd([x for x, g in zip(run.rot_rss, ok, strict=True) if g])
            stats[f"{method} {label}"] = dict(
                success_rate=float(ok.mean()), time_ms=t, iterations=it, pos_rss=pr, rot_rss=rr
            )
            rows.append(
                f"| {method.upper()} | {label} | {_pct(float(ok.mean()))} | {t[0]:.3f} / "
                f"{t[1]:.3f} | {it[0]:.1f} / {it[1]:.1f} | {pr[0]:.1e} / {pr[1]:.1e} | "
                f"{rr[0]:.1e} / {rr[1]:.1e} |"
            )
        th = THESIS_TABLE_5_3[method]
        rows.append(
            f"| {method.upper()} | **thesis Table 5.3** (MATLAB, 100 targets) | n/a | "
            f"{th['time_ms'][0]} / {th['time_ms'][1]} | {th['iterations'][0]} / "
            f"{th['iterations'][1]} | {th['pos_rss'][0]:.1e} / {th['pos_rss'][1]:.1e} | "
            f"{th['rot_rss'][0]:.1e} / {th['rot_rss'][1]:.1e} |"
        )
    return head + "\n".join(rows) + "\n", stats


def warm_table(rows, base):
    head = (
        "| solver | success | median µs | p99 µs | max µs | mean iters | jumps "
        f"| max joint step rad | median / {base[0]} median | p99 / {base[0]} p99 |\n"
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n"
    )
    out = []
    for name, s in rows:
        out.append(
            f"| {name} | {_pct(s['success_rate'])} | {_f(s['median_us'])} | {_f(s['p99_us'])} | "
            f"{_f(s['max_us'])} | {_f(s['mean_iters'], 1)} | {s['jumps']} | "
            f"{s['max_joint_step_rad']:.1e} | "
            f"{_ratio(s['median_us'], base[1] and base[1]['median_us'])} | "
            f"{_ratio(s['p99_us'], base[1] and base[1]['p99_us'])} |"
        )
    return head + "\n".join(out) + "\n"


def cold_table(rows, base):
    head = (
        "| solver | restarts | success | failures (accuracy / limits) | median µs | p99 µs "
        f"| max µs | mean iters | median / {base[0]} median |\n"
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|\n"
    )
    out = []
    for name, restarts, s in rows:
        f = s["failures"]
        out.append(
            f"| {name} | {restarts} | {_pct(s['success_rate'])} ({s['n_success']}/{s['n']}) | "
            f"{f['accuracy']} / {f['limits']} | {_f(s['median_us'])} | {_f(s['p99_us'])} | "
            f"{_f(s['max_us'])} | {_f(s['mean_iters'], 1)} | "
            f"{_ratio(s['median_us'], base[1] and base[1]['median_us'])} |"
        )
    return head + "\n".join(out) + "\n"


def arbitrary_table(rows, base, budget_s):
    ms = budget_s * 1e3
    head = (
        f"| solver | restarts | success (any time) | success within {ms:g} ms | median µs "
        f"| p99 µs | max µs | mean iters | median / {base[0]} median |\n"
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|\n"
    )
    out = []
    for name, restarts, s in rows:
        n_b = round(s["success_within_budget"] * s["n"])
        out.append(
            f"| {name} | {restarts} | {_pct(s['success_rate'])} | "
            f"{_pct(s['success_within_budget'])} ({n_b}/{s['n']}) | {_f(s['median_us'])} | "
            f"{_f(s['p99_us'])} | {_f(s['max_us'])} | {_f(s['mean_iters'], 1)} | "
            f"{_ratio(s['median_us'], base[1] and base[1]['median_us'])} |"
        )
    return head + "\n".join(out) + "\n"


def _pick_base(summaries: dict):
    for name in ("rtb ik_LM", "scipy least_squares trf"):
        if name in summaries:
            return name, summaries[name]
    return "n/a", None


# ==============================================================================================
# main
# ==============================================================================================
def run_peers(peers, warm_cases, path, targets, seeds, budget_s, rows):
    """Run every peer on (targets, seeds); append its table row to ``rows``; summaries by name."""
    summaries = {}
    for a in peers:
        warm_up(a, warm_cases, path)
        s = run_set(a, targets, seeds).summary(budget_s)
        summaries[a.name] = s
        restarts = {"rtb ik_LM": "<= 99 (unseeded)", "rtb ik_LM slimit=1": 0}.get(a.name, "-")
        rows.append((a.name, restarts, s))
    return summaries


def run_ours(adapter, restarts, warm_cases, path, targets, seeds, budget_s=None):
    """Warm up one of our solvers and time it on (targets, seeds): its row of a table."""
    warm_up(adapter, warm_cases, path)
    return adapter.name, restarts, run_set(adapter, targets, seeds).summary(budget_s)


def add_peer_rows(peers, warm_cases, path, targets, seeds, budget_s, rows):
    """Append the peers' rows to ``rows`` (after ours); the ratios' base, summaries by name."""
    base = _pick_base(run_peers(peers, warm_cases, path, targets, seeds, budget_s, rows))
    return base, {name: s for name, _, s in rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description="IK benchmark: our NR / LM / BFGS beside the thesis and peers",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__,
    )
    ap.add_argument("--seed", type=int, default=0, help="case seed (default 0)")
    ap.add_argument(
        "--n-cold", type=int, default=None, help="cold targets (default 1000; 20 with --quick)"
    )
    ap.add_argument(
        "--n-warm",
        type=int,
        default=None,
        help="teleoperation steps (default 1000; 100 with --quick)",
    )
    ap.add_argument("--quick", action="store_true", help="small counts for a smoke run")
    ap.add_argument(
        "--peers",
        default="all",
        help="comma list of peer groups: scipy, rtb, tracik; 'all' (default, those installed) "
        "or 'none'",
    )
    ap.add_argument(
        "--restarts", type=int, default=50, help="random restarts of our LM / BFGS (default 50)"
    )
    ap.add_argument(
        "--budget-ms",
        type=float,
        default=5.0,
        help="time budget of an arbitrary-seed solve (5 ms)",
    )
    ap.add_argument("--json", default=None, metavar="PATH", help="also write the results as JSON")
    args = ap.parse_args(argv)
    n_cold = args.n_cold if args.n_cold is not None else (20 if args.quick else 1000)
    n_warm = args.n_warm if args.n_warm is not None else (100 if args.quick else 1000)
    budget_s = args.budget_ms * 1e-3
    if args.peers.strip().lower() == "all":
        groups = list(PEER_GROUPS)
    elif args.peers.strip().lower() == "none":
        groups = []
    else:
        groups = [g.strip().lower() for g in args.peers.split(",") if g.strip()]
        unknown = [g for g in groups if g not in PEER_GROUPS]
        if unknown:
            ap.error(f"unknown peer group(s) {unknown}; known: {sorted(PEER_GROUPS)}")
    explicit_peers = args.peers.strip().lower() not in ("all",)

    t_all = time.perf_counter()
    kin = cases_mod.NumpyKinematics()
    cold = cases_mod.make_cold_cases(args.seed, n_cold, kin)
    path = cases_mod.make_warm_path(args.seed, n_warm, kin)
    arbitrary_q0 = cases_mod.make_arbitrary_seeds(args.seed, n_cold, kin)
    warm_cases = cases_mod.make_cold_cases(args.seed + 7919, N_WARMUP, kin)
    qs_check = cases_mod.random_configurations(args.seed, N_FK_CHECK, kin)
    targets = [c.T for c in cold]
    cold_q0 = [c.q0 for c in cold]
    numpy_fk_disc = max(float(np.abs(kin.fk(q) - forward_kinematics(q)).max()) for q in qs_check)
    p = path.params
    rev = git_revision()
    print(f"# IK benchmark (seed {args.seed})\n")
    print(
        f"{_dt.date.today().isoformat()}, commit {rev or 'unknown'}, Python "
        f"{platform.python_version()}, numpy {pkg_version('numpy')}, scipy "
        f"{pkg_version('scipy')}, numba {pkg_version('numba')}, {os.cpu_count()} CPUs.\n"
    )
    print(
        f"Cases: {n_cold} cold targets (q_true uniform in the limits, q0 = q_true + U(+-45 deg), "
        f"clipped); {n_warm}-step teleoperation path at {p['rate_hz']:g} Hz "
        f"({p['band_hz'][0]}-{p['band_hz'][1]} Hz, {p['amp_mm']} mm / {p['rot_mrad']} mrad RMS "
        f"offsets: step {p['step_mm_rms']:.3f} mm RMS, {p['step_mm_max']:.3f} mm max, excursion "
        f"{p['excursion_mm_max']:.2f} mm max); {n_cold} arbitrary seeds (q0 uniform in the "
        f"limits). Our FK vs the numpy reference FK: max |dT| = {numpy_fk_disc:.1e}.\n"
    )
    print(
        f"Success: position error < {POS_TOL:g} m, rotation error < {ROT_TOL:g} rad (geodesic), "
        f"all joints within the limits (+{LIMIT_SLACK:g} rad), checked with our FK; the solver's "
        "own flag is not trusted.\n",
        flush=True,
    )

    # ---- peers ---------------------------------------------------------------------------------
    peers, peer_rows = [], []
    for g in groups:
        for P in PEER_GROUPS[g]:
            a = P()
            row = dict(
                name=a.name, package=a.package, version=pkg_version(a.package), settings=a.settings
            )
            try:
                a.setup()
                if a.own_fk:
                    disc = fk_agreement(a, qs_check)
                    row["fk_max_discrepancy"] = disc
                    row["status"] = (
                        "ok"
                        if disc <= FK_AGREEMENT_TOL
                        else f"dropped: FK disagrees by {disc:.1e}"
                    )
                else:
                    row["status"] = "ok"
            except Unavailable as ex:
                row["status"] = f"not installed ({ex})"
            except Exception as ex:  # pragma: no cover
                row["status"] = f"setup failed: {ex!r}"
            peer_rows.append(row)
            if row["status"] == "ok":
                peers.append(a)
            elif explicit_peers:
                print(f"warning: peer {a.name}: {row['status']}", file=sys.stderr)
    print(
        "Peers (FK checked against ours on "
        f"{N_FK_CHECK} random configurations; a peer is dropped above {FK_AGREEMENT_TOL:g}):\n"
    )
    print("| peer | package | version | FK max discrepancy | status |\n|---|---|---|---:|---|")
    for r in peer_rows:
        disc = (
            "runs on the numpy reference FK"
            if "fk_max_discrepancy" not in r
            else f"{r['fk_max_discrepancy']:.1e}"
        )
        print(f"| {r['name']} | {r['package']} | {r['version'] or '-'} | {disc} | {r['status']} |")
    print(flush=True)

    results = dict(thesis={}, warm={}, cold={}, arbitrary={})

    # ---- 1. thesis experiment (cold cases, single search) ---------------------------------------
    configs = [
        ("default", IKOptions()),
        ("thesis (Table 5.2)", IKOptions.thesis()),
        ("Table 5.2, thesis stop rules only", IKOptions.thesis(stop_at_tolerance=False)),
    ]
    thesis_runs = {m: [] for m in METHODS}
    ours_single = {}
    t0 = time.perf_counter()
    for method in METHODS:
        for label, opts in configs:
            a = Ours(method, opts, label)
            warm_up(a, warm_cases, path)
            run = run_set(a, targets, cold_q0, with_rss=True)
            thesis_runs[method].append((label, run))
            if label == "default":
                ours_single[method] = run
    t_thesis = time.perf_counter() - t0
    table1, thesis_stats = thesis_table(thesis_runs)
    results["thesis"] = thesis_stats
    for method in METHODS:
        for label, run in thesis_runs[method]:
            results["thesis"][f"{method} {label}"]["summary"] = run.summary()
    print(
        f"## 1. The thesis's experiment: {n_cold} random targets within the limits, +-45 deg "
        "initial error\n"
    )
    print(
        "Single search from q0. RSS (thesis eq. 3.2): e = T_target[:3, :] - T(q)[:3, :] at the "
        "solution; position RSS = sum of its 3 squared position entries [m^2], orientation RSS = "
        "sum of its 9 squared rotation-matrix entries. Time and iterations: mean / sample stdev "
        "over all solves; RSS over the successful ones. *default*: our options (stop at the 1e-6 "
        "tolerance); *thesis (Table 5.2)*: `IKOptions.thesis()` (also stops at the tolerance); "
        "*thesis stop rules only*: Table 5.2 with `stop_at_tolerance=False`, i.e. NR eq. 3.4, LM "
        "phi <= 1e-20, BFGS |grad| <= 1e-12, which is what the thesis's RSS values reflect. The "
        "thesis times are MATLAB on its hardware.\n"
    )
    print(table1, flush=True)

    # ---- 2. teleoperation ----------------------------------------------------------------------
    t0 = time.perf_counter()
    warm_summaries = {}
    for a in (
        [Ours(m, IKOptions(), "") for m in METHODS]
        + [Ours("lm", IKOptions.thesis(), "thesis")]
        + peers
    ):
        warm_up(a, warm_cases, path)
        warm_summaries[a.name] = run_warm(a, path).summary()
    t_warm = time.perf_counter() - t0
    wbase = _pick_base(warm_summaries)
    results["warm"] = warm_summaries
    print(f"## 2. Teleoperation: {n_warm}-step warm-started path at 1 kHz\n")
    print(
        "Each solve starts from the previous solution (clipped to the limits). Default options "
        f"unless noted. A jump is a step in which any joint moved more than {JUMP_RAD} rad (the "
        f"reference tracker never moves a joint more than {p['ref_joint_step_max_rad']:.1e} rad "
        "per step). Times include failed solves.\n"
    )
    print(warm_table(list(warm_summaries.items()), wbase), flush=True)

    # ---- 3. cold targets ------------------------------------------------------------------------
    t0 = time.perf_counter()
    cold_rows = []
    for method in METHODS:
        cold_rows.append((f"ours {method}", 0, ours_single[method].summary()))
        if method == "nr":
            continue
        a = Ours(method, IKOptions(restarts=args.restarts), f"restarts={args.restarts}")
        cold_rows.append(run_ours(a, args.restarts, warm_cases, path, targets, cold_q0))
    cbase, results["cold"] = add_peer_rows(
        peers, warm_cases, path, targets, cold_q0, None, cold_rows
    )
    t_cold = time.perf_counter() - t0
    print(f"## 3. Cold targets: {n_cold} cases (q0 within +-45 deg of a solution)\n")
    print(
        "Single search (restarts 0) and with random restarts (uniform in the limits, reproducible "
        "from `restart_seed`). The single-search rows are the *default* rows of table 1.\n"
    )
    print(cold_table(cold_rows, cbase), flush=True)

    # ---- 4. arbitrary seeds ---------------------------------------------------------------------
    t0 = time.perf_counter()
    arb_rows = []
    for method in ("lm", "bfgs"):
        for restarts in (0, args.restarts):
            opts = IKOptions(restarts=restarts, time_budget_s=budget_s if restarts else None)
            a = Ours(
                method,
                opts,
                f"restarts={restarts}" + (f", time_budget_s={budget_s:g}" if restarts else ""),
            )
            arb_rows.append(
                run_ours(a, restarts, warm_cases, path, targets, arbitrary_q0, budget_s)
            )
    # a tuning variant: shorter local searches, more of them within the same budget
    a = Ours(
        "lm",
        IKOptions(restarts=200, max_iterations=30, time_budget_s=budget_s),
        f"restarts=200, max_iterations=30, time_budget_s={budget_s:g} (variant)",
    )
    arb_rows.append(run_ours(a, 200, warm_cases, path, targets, arbitrary_q0, budget_s))
    abase, results["arbitrary"] = add_peer_rows(
        peers, warm_cases, path, targets, arbitrary_q0, budget_s, arb_rows
    )
    t_arb = time.perf_counter() - t0
    print(f"## 4. Arbitrary seeds: the {n_cold} cold targets from q0 uniform in the limits\n")
    print(
        f"A solve counts within {args.budget_ms:g} ms only if it succeeded and its wall time was "
        f"<= {args.budget_ms:g} ms. Our `time_budget_s` bounds the whole solve, restarts included "
        "(checked between local searches, so a solve can overrun it by at most one search). "
        "TRAC-IK has its own 5 ms timeout. The *variant* row is not a default: it shows the "
        "effect of shorter local searches (rtb uses 30 iterations per search).\n"
    )
    print(arbitrary_table(arb_rows, abase, budget_s), flush=True)

    # ---- 5. targets -----------------------------------------------------------------------------
    lm_w = warm_summaries["ours lm"]
    rtb_w = warm_summaries.get("rtb ik_LM")
    cold_r = results["cold"]
    arb_r = results["arbitrary"]
    lm_arb = arb_r[f"ours lm restarts={args.restarts}, time_budget_s={budget_s:g}"]
    bfgs_arb = arb_r[f"ours bfgs restarts={args.restarts}, time_budget_s={budget_s:g}"]

    def check(ok):
        return "n/a" if ok is None else ("**pass**" if ok else "**FAIL**")

    tgt = [
        (
            "warm LM median <= 1.0x rtb ik_LM median",
            f"{lm_w['median_us']:.1f} µs vs {rtb_w['median_us']:.1f} µs = "
            f"{lm_w['median_us'] / rtb_w['median_us']:.2f}x"
            if rtb_w
            else f"{lm_w['median_us']:.1f} µs (rtb not installed)",
            None if not rtb_w else lm_w["median_us"] <= TARGET_WARM_RATIO * rtb_w["median_us"],
        ),
        (
            "warm LM p99 <= 100 µs",
            f"{lm_w['p99_us']:.1f} µs",
            lm_w["p99_us"] <= TARGET_WARM_P99_US,
        ),
        (
            "warm LM zero jumps (and 100 % success)",
            f"{lm_w['jumps']} jumps, {_pct(lm_w['success_rate'])}",
            lm_w["jumps"] == 0 and lm_w["success_rate"] == 1.0,
        ),
    ]
    for method in ("lm", "bfgs"):
        s = cold_r[f"ours {method} restarts={args.restarts}"]
        tgt.append(
            (
                f"cold {method.upper()} 100 % (restarts={args.restarts}, {n_cold} cases)",
                f"{_pct(s['success_rate'])} ({s['n_success']}/{s['n']}); single search "
                f"{_pct(cold_r[f'ours {method}']['success_rate'])}",
                s["success_rate"] >= TARGET_COLD_SUCCESS,
            )
        )
    for method, s in (("LM", lm_arb), ("BFGS", bfgs_arb)):
        tgt.append(
            (
                f"arbitrary seeds {method} with restarts >= 99.9 % within {args.budget_ms:g} ms",
                _pct(s["success_within_budget"]),
                s["success_within_budget"] >= TARGET_ARBITRARY,
            )
        )
    print("## 5. Targets\n")
    print("| target | measured | |\n|---|---|---|")
    for name, measured, ok in tgt:
        print(f"| {name} | {measured} | {check(ok)} |")
    print()
    results["targets"] = [dict(target=n, measured=m, passed=ok) for n, m, ok in tgt]

    # ---- 6. kernel costs ------------------------------------------------------------------------
    t0 = time.perf_counter()
    kc = kernel_costs(args.seed, n=300 if args.quick else 2000)
    t_kern = time.perf_counter() - t0
    results["kernel_costs_us"] = kc
    print("## 6. Kernel costs (per call, median of 5 repeats)\n")
    print("| kernel | µs |\n|---|---:|")
    for label, key in (
        ("numpy FK + 6x7 Jacobian (`ik_cases.NumpyKinematics.jacobian`)", "numpy_fk_jacobian_us"),
        ("numpy FK + 12x7 residual Jacobian (the scipy peer's)", "numpy_residual12_jacobian_us"),
        ("numpy 7x7 `np.linalg.solve`", "numpy_solve7_us"),
        ("numba `forward_kinematics`", "numba_fk_us"),
        ("numba `geometric_jacobian`", "numba_jacobian_us"),
        (
            "numba `forward_kinematics` + `geometric_jacobian` (public wrappers, 2 FK passes)",
            "numba_fk_plus_jacobian_us",
        ),
        ("numba FK + 6x7 Jacobian kernels on preallocated buffers", "numba_raw_fk_jacobian_us"),
        (
            "numba `_ik_kernels.evaluate`: FK + residual + 15x7 Jacobian (one LM evaluation)",
            "numba_raw_evaluate_us",
        ),
        (
            "floor of a numpy warm solve: 2 x (FK + Jacobian) + 1 solve",
            "numpy_warm_solve_floor_us",
        ),
    ):
        print(f"| {label} | {kc[key]:.1f} |")
    print(f"| our warm LM solve, median (table 2) | {lm_w['median_us']:.1f} |")
    print()

    # ---- failures (reproducers) -----------------------------------------------------------------
    print(
        "## Failures of our solvers (case indices; reproduce with ik_cases and the options "
        "shown)\n"
    )
    any_fail = False
    for section in ("cold", "arbitrary", "warm"):
        for name, s in results[section].items():
            if not name.startswith("ours"):
                continue
            if s.get("n_failed"):
                any_fail = True
                print(
                    f"- {section} / {name}: {s['n_failed']} failed {s['failures']}; "
                    f"solver's stop reasons of the failed solves {s.get('failure_reasons', {})}; "
                    f"first cases {s['failed_cases'][:10]}"
                )
    if not any_fail:
        print("- none")
    total = time.perf_counter() - t_all
    print(
        f"\nWall time: total {total:.1f} s (thesis experiment {t_thesis:.1f} s, teleoperation "
        f"{t_warm:.1f} s, cold {t_cold:.1f} s, arbitrary seeds {t_arb:.1f} s, kernels "
        f"{t_kern:.1f} s)."
    )

    if args.json:
        meta = dict(
            date=_dt.date.today().isoformat(),
            commit=rev,
            seed=args.seed,
            n_cold=n_cold,
            n_warm=n_warm,
            quick=args.quick,
            restarts=args.restarts,
            budget_s=budget_s,
            warm_path=p,
            success_criterion=dict(
                pos_tol_m=POS_TOL, rot_tol_rad=ROT_TOL, limit_slack_rad=LIMIT_SLACK
            ),
            jump_threshold_rad=JUMP_RAD,
            numpy_fk_discrepancy=numpy_fk_disc,
            python=platform.python_version(),
            cpu_count=os.cpu_count(),
            machine=platform.machine(),
            versions={
                k: pkg_version(k)
                for k in (
                    "numpy",
                    "scipy",
                    "numba",
                    "roboticstoolbox-python",
                    "spatialmath-python",
                    "pytracik",
                )
            },
            total_s=total,
            timing=(
                "perf_counter around each solve call, gc disabled, warm-up first, 1 BLAS thread"
            ),
        )
        out = dict(meta=meta, peers=peer_rows, thesis_table_5_3=THESIS_TABLE_5_3, results=results)
        Path(args.json).write_text(json.dumps(out, indent=1, default=_json_default) + "\n")
        print(f"wrote {args.json}")
    return 0


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


if __name__ == "__main__":
    sys.exit(main())
