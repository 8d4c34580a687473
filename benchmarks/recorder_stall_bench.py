"""Robot samples a recorder loses when it is held off the CPU mid-trial (SIGSTOP, then SIGCONT).

For each hold (default 0.5, 1 and 2 s) a fresh 500 Hz trial graph is brought up as the runner
does (``tests/graph_harness.py``), the recorder is stopped 2 s into the perturbation, continued
after the hold, given 2 s to catch up, and the graph closed; the table has, per robot stream, the
samples published in the window (the hold plus 0.5 s either side, as the observer received them)
that the bag lacks, and the gaps the recorder itself reported in ``/recorder/status``.

``--stock-transport`` gives the graph the stock shared-memory transport of Fast DDS instead of
the runner's profile (``stiffness_node/config/fastdds_graph.xml``): the numbers before the fix.

Run: ``.venv/bin/python benchmarks/recorder_stall_bench.py [--holds 0.5 1 2] [--repeat N]
[--stock-transport]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RATE_HZ = 500.0


def main(argv: list[str] | None = None) -> int:
    """Print the table of samples lost per stream and hold; 0 when every trial ran."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--holds", type=float, nargs="+", default=[0.5, 1.0, 2.0])
    parser.add_argument("--repeat", type=int, default=1, help="trials per hold")
    parser.add_argument(
        "--stock-transport",
        action="store_true",
        help="the stock Fast DDS shared-memory transport instead of the graph's profile",
    )
    args = parser.parse_args(argv)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"  # before rclpy is imported
    sys.path.insert(0, str(ROOT / "tests"))
    from graph_harness import TrialGraph, next_domain_id
    from recorder_stall import ROBOT_TOPICS, stalled_trial, stock_profile

    rows = []
    with tempfile.TemporaryDirectory(prefix="recorder_stall_") as tmp:
        if args.stock_transport:  # the caller's own profile: the runner does not add the graph's
            os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(stock_profile(Path(tmp)))
        for hold_s in args.holds:
            for run in range(args.repeat):
                work = Path(tmp) / f"hold{hold_s:g}_{run}"
                with TrialGraph(  # normal scheduling, as its table was measured
                    work, next_domain_id(), duration_s=12.0, rate_hz=RATE_HZ, realtime_priority=0
                ) as system:
                    system.bring_up()
                    loss = stalled_trial(system, hold_s)
                reported = loss.recorder_status.get("lost", "?")
                rows.append(
                    [f"{hold_s:g}", str(loss.published)]
                    + [str(loss.missing[t]) for t in ROBOT_TOPICS]
                    + [reported, str(loss.grid_gaps)]
                )
                print(f"hold {hold_s:g} s run {run}: {loss}", flush=True)
    header = ["hold [s]", "published"] + list(ROBOT_TOPICS) + ["reported lost", "sim skips"]
    print("\n| " + " | ".join(header) + " |")
    print("|" + "|".join(" --- " for _ in header) + "|")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
