"""Scheduling of the cyclic loop threads and of the processes that run them.

The loop threads are sim_bridge's FRI loop, the IK command loop and the perturbation. Timer slack
and scheduling policy are per thread on Linux: call the loop functions from the loop thread.

Notes
-----
* Timer slack: Linux may end a sleep up to the thread's slack late (50 us by default) to batch
  wake-ups; a loop with a 1 ms deadline wants 1 ns.
* SCHED_FIFO (``realtime_priority`` 1-99, default off): what real FRI deployments run with; needs
  CAP_SYS_NICE or an rtprio limit, and is refused (with the reason) otherwise.
* The whole process SCHED_FIFO (:func:`prepare_process`, what ``chrt -f -a`` does): a loop's
  messages go through DDS's threads (the shared-memory listener that receives a sample, the
  thread that wakes the wait set), so a real-time loop whose DDS threads wait behind normal work
  still answers late.
* A CPU wake-up latency request of 0 (Linux PM QoS, ``/dev/cpu_dma_latency``, held while the
  process runs; what ``cyclictest`` and tuned's latency profiles do): idle CPUs then poll instead
  of halting, so a timer or a message wakes a thread without the exit latency of a halted
  (virtual) CPU. It costs power (idle CPUs spin), not CPU time of the process; with
  ``realtime_priority`` only.
* The objects that exist once a node is up (modules, compiled kernels, the node) are moved out of
  the garbage collector's generations (``gc.freeze``): a full collection then does not walk them
  in a loop thread.
"""

from __future__ import annotations

import ctypes
import gc
import os
import struct
import sys
from typing import Any, NamedTuple

__all__ = [
    "PR_SET_TIMERSLACK",
    "LOOP_TIMER_SLACK_NS",
    "GIL_SWITCH_INTERVAL_S",
    "set_thread_timer_slack",
    "set_thread_realtime_priority",
    "set_process_realtime_priority",
    "request_cpu_wakeup_latency",
    "LoopScheduling",
    "prepare_loop_thread",
    "prepare_process",
]

#: prctl option of linux/prctl.h; the slack is per thread.
PR_SET_TIMERSLACK = 29
LOOP_TIMER_SLACK_NS = 1
#: The PM QoS device of Linux: an int32 written to it bounds the CPU wake-up latency [us] while
#: the file is open.
CPU_DMA_LATENCY_DEVICE = "/dev/cpu_dma_latency"
_cpu_latency_requests: list[int] = []  # open descriptors: a request lasts until its file is closed
#: GIL switch interval of a process with a cyclic loop thread [s] (Python's default: 5 ms).
GIL_SWITCH_INTERVAL_S = 2e-4


def set_thread_timer_slack(slack_ns: int) -> bool:
    """Set the calling thread's timer slack [ns] (Linux); return False where that is impossible.

    Linux may end a sleep up to the slack late (50 us by default) to batch wake-ups; a cyclic
    loop wants its deadline.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return False
    return (
        prctl(
            ctypes.c_int(PR_SET_TIMERSLACK),
            ctypes.c_ulong(slack_ns),
            ctypes.c_ulong(0),
            ctypes.c_ulong(0),
            ctypes.c_ulong(0),
        )
        == 0
    )


def set_thread_realtime_priority(priority: int) -> str:
    """Run the calling thread SCHED_FIFO at ``priority`` (1-99); return '' or why not.

    On Linux ``sched_setscheduler(0, ...)`` applies to the calling thread only.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except AttributeError:
        return "SCHED_FIFO is not available on this platform"
    except OSError as err:
        return f"{err.strerror} (needs CAP_SYS_NICE or an rtprio limit)"
    return ""


def set_process_realtime_priority(priority: int) -> str:
    """Run every thread of this process SCHED_FIFO at ``priority`` (1-99); return '' or why not.

    Threads created afterwards inherit it from their creator (Linux, default thread attributes).
    """
    try:
        thread_ids = [int(name) for name in os.listdir("/proc/self/task")]
    except (FileNotFoundError, AttributeError):
        return "the threads of the process cannot be listed on this platform"
    for thread_id in thread_ids:
        try:
            os.sched_setscheduler(thread_id, os.SCHED_FIFO, os.sched_param(priority))
        except ProcessLookupError:
            continue  # the thread ended meanwhile
        except AttributeError:
            return "SCHED_FIFO is not available on this platform"
        except OSError as err:
            return f"{err.strerror} (needs CAP_SYS_NICE or an rtprio limit)"
    return ""


def request_cpu_wakeup_latency(latency_us: int = 0, device: str = CPU_DMA_LATENCY_DEVICE) -> str:
    """Ask Linux to keep every CPU able to wake within ``latency_us``; return '' or why not.

    Linux PM QoS through ``device``. The request holds for the rest of this process's life: it is
    released when the process exits.
    """
    try:
        descriptor = os.open(device, os.O_WRONLY)
    except OSError as err:
        return f"{device}: {err.strerror}"
    try:
        os.write(descriptor, struct.pack("i", latency_us))
    except OSError as err:
        os.close(descriptor)
        return f"{device}: {err.strerror}"
    _cpu_latency_requests.append(descriptor)
    return ""


class LoopScheduling(NamedTuple):
    """How a loop thread runs, for its diagnostics."""

    #: "SCHED_OTHER", "SCHED_FIFO <p>" or "SCHED_OTHER (SCHED_FIFO <p> refused: <why>)"
    scheduling: str
    #: "1 ns", or "default" where it could not be set
    timer_slack: str


def prepare_loop_thread(realtime_priority: int, logger: Any) -> LoopScheduling:
    """Set timer slack 1 ns and, if ``realtime_priority`` > 0, SCHED_FIFO for the calling thread.

    A refusal is logged as a warning on ``logger`` (the loop runs on).

    Returns
    -------
    LoopScheduling
        What the thread got, for the diagnostics.
    """
    if set_thread_timer_slack(LOOP_TIMER_SLACK_NS):
        timer_slack = f"{LOOP_TIMER_SLACK_NS} ns"
    else:
        timer_slack = "default"
        logger.info(
            "cannot set the timer slack of the loop thread: sleeps may end up to 50 us late"
        )
    if not realtime_priority:
        return LoopScheduling("SCHED_OTHER", timer_slack)
    refused = set_thread_realtime_priority(realtime_priority)
    if refused:
        logger.warning(
            f"realtime_priority {realtime_priority}: {refused}; "
            "the loop runs with normal scheduling"
        )
        return LoopScheduling(
            f"SCHED_OTHER (SCHED_FIFO {realtime_priority} refused: {refused})", timer_slack
        )
    return LoopScheduling(f"SCHED_FIFO {realtime_priority}", timer_slack)


def prepare_process(realtime_priority: int, logger: Any) -> str:
    """Prepare a process whose loop thread shares the interpreter with an executor.

    A node's ``main`` calls it once the node, and with it DDS, is up.

    * The GIL is handed over within :data:`GIL_SWITCH_INTERVAL_S` instead of 5 ms: an executor
      callback (parameters, a service, a diagnostics report) must not hold the loop off for a
      whole default switch interval.
    * The objects alive now are frozen out of the garbage collector's generations.
    * If ``realtime_priority`` > 0: SCHED_FIFO for every thread of the process and a CPU wake-up
      latency request of 0. A refusal is logged as a warning on ``logger`` (the node runs on).

    Returns
    -------
    str
        The scheduling, for the diagnostics.
    """
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    gc.collect()
    gc.freeze()
    if not realtime_priority:
        return "SCHED_OTHER"
    refused = set_process_realtime_priority(realtime_priority)
    if refused:
        logger.warning(
            f"realtime_priority {realtime_priority}: {refused}; "
            "the process runs with normal scheduling"
        )
        return f"SCHED_OTHER (SCHED_FIFO {realtime_priority} refused: {refused})"
    refused = request_cpu_wakeup_latency(0)
    if refused:
        logger.warning(
            f"realtime_priority {realtime_priority}: no CPU wake-up latency request ({refused}): "
            "wake-ups may take 0.1-0.2 ms"
        )
        return f"SCHED_FIFO {realtime_priority} (no CPU latency request: {refused})"
    return f"SCHED_FIFO {realtime_priority}, CPU wake-up latency 0 us"
