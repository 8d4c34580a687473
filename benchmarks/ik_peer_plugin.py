"""Our solvers as plug-ins of the shared IK peer harness (``ik_peers/peers_ik.py --solver``).

The harness (outside this repository) runs every peer on its own cases and re-checks success with
its own numpy FK, an independent cross-check of ``ik_bench.py``::

    .venv/bin/python ../shared/ik_peers/peers_ik.py --only "rtb ik_LM,trac-ik" --json '' \\
        --solver benchmarks/ik_peer_plugin.py:solve_lm \\
        --solver benchmarks/ik_peer_plugin.py:solve_lm_restarts

Interface: ``f(T_target 4x4, q0 (7,) rad) -> (q, success, iterations)``.
"""

from iiwa_ik_node.solvers import IKOptions, IKSolver

_LM = IKSolver("lm")
_LM_RESTARTS = IKSolver("lm", IKOptions(restarts=50, time_budget_s=0.005))
_BFGS = IKSolver("bfgs")


def _plug(solver: IKSolver):
    def solve(T_target, q0):
        result = solver.solve(T_target, q0)
        return result.q, result.success, result.iterations

    return solve


solve_lm = _plug(_LM)
solve_lm_restarts = _plug(_LM_RESTARTS)
solve_bfgs = _plug(_BFGS)
