"""What the ROS benchmarks share: their processes' environment, CPU time and real-time mode."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

CLOCK_TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


def bench_env() -> dict[str, str]:
    """Environment for benchmark processes.

    Localhost discovery, their own domain and log dir, one BLAS thread.
    """
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"  # never multicast out of the machine
    env.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))
    env.setdefault("ROS_LOG_DIR", os.path.join(tempfile.gettempdir(), "iiwa_bench_ros_log"))
    env.setdefault("OMP_NUM_THREADS", "1")
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    return env


def require_realtime_priority(priority: int) -> None:
    """Put this process into real-time mode at ``priority`` (0: leave it); refusal is an error."""
    if not priority:
        return
    from iiwa_common.realtime import set_process_realtime_priority

    refused = set_process_realtime_priority(priority)
    if refused:
        raise RuntimeError(f"--realtime-priority {priority}: {refused}")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time [s] of a process (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) * CLOCK_TICK_S
