"""Stiffness trials against the simulator emulating lbr_fri_ros2_stack: its defaults and better.

Each row is one trial of ``stiffness_experiment --robot lbr_sim`` (``stiffness_node.experiment
.run_trial``: every node in ``/lbr``, the perturbation and the analysis from the joint states,
the force from the stack's estimated wrench ``/lbr/force_torque_broadcaster/wrench``), with the
simulator's stack settings of the row:

* ``update_rate``: the controller manager's rate (the trial's ``--rate``: joint states, commands,
  the wrench);
* ``tau``: ``joint_position_tau``, the exponential smoothing of the commands [s];
* ``deadband``: the wrench estimator's force / torque thresholds [N, Nm];
* ``damping``: the estimator's damped pseudo-inverse;
* ``torque filter``: the cutoff of the low-pass on the external joint torque before the estimate
  (the wrench comes at the update rate).

The table gives the relative Frobenius errors of K, B and I against the simulated arm's truth,
the mean band coherence of the three force axes, and the robot's safety stops. The first row is
the stack's defaults.

Run: ``.venv/bin/python benchmarks/lbr_stack_bench.py [--duration 45] [--seed 0] [--rows all]``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

from bench_common import bench_env

#: name -> (update_rate [Hz], tau [s], force and torque deadband, damping, torque cutoff [Hz])
ROWS = {
    "stack defaults": (100.0, 0.04, (2.0, 0.5), 0.2, 10.0),
    "no deadband, damping 0.01": (100.0, 0.04, (0.0, 0.0), 0.01, 10.0),
    "and the torque filter at 40 Hz": (100.0, 0.04, (0.0, 0.0), 0.01, 40.0),
    "and tau 0.005 s": (100.0, 0.005, (0.0, 0.0), 0.01, 40.0),
    "recommended: 500 Hz, tau 0.005 s, no deadband, damping 0.01, torque filter 200 Hz": (
        500.0,
        0.005,
        (0.0, 0.0),
        0.01,
        200.0,
    ),
}


def run_row(name: str, duration_s: float, seed: int, work_dir: Path) -> dict[str, float | str]:
    """Run the trial of row ``name``; its errors, coherence and stops."""
    from stiffness_node.experiment import TrialOptions, run_trial

    rate_hz, tau_s, (force_th, torque_th), damping, torque_cutoff_hz = ROWS[name]
    options = TrialOptions(
        trial_dir=work_dir / f"row{list(ROWS).index(name)}",
        duration_s=duration_s,
        rate_hz=rate_hz,
        seed=seed,
        robot="lbr_sim",
        node_overrides={
            "sim_bridge": {
                "joint_position_tau_s": tau_s,
                "ft_thresholds": [force_th] * 3 + [torque_th] * 3,
                "ft_damping": damping,
                "external_torque_cutoff_hz": torque_cutoff_hz,
                "ft_update_rate_hz": int(rate_hz),
            }
        },
    )
    result = run_trial(options, log=lambda line: None)
    report = json.loads((result.analysis_dir / "report.json").read_text())
    truth = report["ground_truth"]
    return {
        "row": name,
        "K": truth["stiffness"]["relative_frobenius_error"],
        "B": truth["viscosity"]["relative_frobenius_error"],
        "I": truth["inertia"]["relative_frobenius_error"],
        "coherence": sum(report["coherence"]["band_mean_per_force_axis"]) / 3,
        "stops": result.safety_stops,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--duration", type=float, default=45.0, help="perturbation [s]")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--rows", default="all", help="'all' or a comma list of row numbers (0 = the defaults)"
    )
    args = parser.parse_args()
    os.environ.update(bench_env())
    names = list(ROWS)
    if args.rows != "all":
        names = [names[int(i)] for i in args.rows.split(",")]
    print(f"\n{args.duration:g} s trials, seed {args.seed}, robot lbr_sim\n")
    print("| stack settings | K error | B error | I error | mean coherence | safety stops |")
    print("|---|---|---|---|---|---|", flush=True)
    with tempfile.TemporaryDirectory(prefix="lbr_stack_bench_") as tmp:
        for name in names:
            row = run_row(name, args.duration, args.seed, Path(tmp))
            print(
                f"| {row['row']} | {100 * row['K']:.1f} % | {100 * row['B']:.1f} % | "
                f"{100 * row['I']:.1f} % | {row['coherence']:.2f} | {row['stops']} |",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
