"""Loop-thread scheduling (iiwa_common.realtime): the timer slack is set per thread, SCHED_FIFO is
applied or refused with the reason, and the loop is told what it runs with."""

import ctypes
import os
import threading

from iiwa_common import realtime

PR_GET_TIMERSLACK = 30


class Logger:
    def __init__(self):
        self.warnings, self.infos = [], []

    def warning(self, text):
        self.warnings.append(text)

    def info(self, text):
        self.infos.append(text)


def in_new_thread(function):
    result = []
    thread = threading.Thread(target=lambda: result.append(function()))
    thread.start()
    thread.join()
    return result[0]


def test_normal_scheduling_sets_the_timer_slack_of_the_calling_thread_only():
    prctl = ctypes.CDLL(None).prctl
    logger = Logger()
    slack_before = prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
    scheduling, slack = in_new_thread(
        lambda: (realtime.prepare_loop_thread(0, logger), prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0))
    )
    assert scheduling == ("SCHED_OTHER", "1 ns") and slack == realtime.LOOP_TIMER_SLACK_NS
    assert prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0) == slack_before  # this thread untouched
    assert not logger.warnings


def test_a_refused_priority_is_reported_and_the_loop_runs_on(monkeypatch):
    monkeypatch.setattr(
        realtime, "set_thread_realtime_priority", lambda priority: "not permitted here"
    )
    logger = Logger()
    scheduling = in_new_thread(lambda: realtime.prepare_loop_thread(20, logger))
    assert scheduling.scheduling == "SCHED_OTHER (SCHED_FIFO 20 refused: not permitted here)"
    assert logger.warnings and "realtime_priority 20" in logger.warnings[0]


def test_an_accepted_priority_is_reported(monkeypatch):
    monkeypatch.setattr(realtime, "set_thread_realtime_priority", lambda priority: "")
    assert (
        in_new_thread(lambda: realtime.prepare_loop_thread(20, Logger())).scheduling
        == "SCHED_FIFO 20"
    )


def test_realtime_priority_applies_to_the_thread_or_says_why_not(monkeypatch):
    def try_fifo():
        return realtime.set_thread_realtime_priority(1), os.sched_getscheduler(0)

    reason, policy = in_new_thread(try_fifo)
    assert (policy != os.SCHED_FIFO) if reason else (policy == os.SCHED_FIFO)
    assert os.sched_getscheduler(0) != os.SCHED_FIFO  # this thread is unchanged

    def refuse(*args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    assert realtime.set_thread_realtime_priority(1).startswith(
        "Operation not permitted (needs CAP_SYS_NICE"
    )


PROCESS_PRIORITY_PROBE = """
import json, os, sys, threading, time
from iiwa_common import realtime
stop = threading.Event()
before = threading.Thread(target=stop.wait)  # a thread that exists already (as DDS's do)
before.start()
class Logger:
    def warning(self, text): print(text, file=sys.stderr)
scheduling = realtime.prepare_process(1, Logger())
policies = {}
after = threading.Thread(target=lambda: policies.update(after=os.sched_getscheduler(0)))
after.start()
after.join()
policies.update({tid: os.sched_getscheduler(int(tid)) for tid in os.listdir("/proc/self/task")})
stop.set(); before.join()
result = {"scheduling": scheduling, "policies": policies}
result["switch_interval"] = sys.getswitchinterval()
print(json.dumps(result))
"""


def test_process_priority_applies_to_every_thread_and_to_threads_started_later():
    """In a child process (this one must keep normal scheduling)."""
    import json
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-c", PROCESS_PRIORITY_PROBE],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout
    result = json.loads(out)
    assert abs(result["switch_interval"] - realtime.GIL_SWITCH_INTERVAL_S) < 1e-9
    assert len(result["policies"]) >= 3  # main, the earlier thread, the later thread
    if result["scheduling"].startswith("SCHED_FIFO 1"):
        assert set(result["policies"].values()) == {os.SCHED_FIFO}
    else:  # refused here (no CAP_SYS_NICE): said so, nothing changed
        assert (
            "refused" in result["scheduling"] and os.SCHED_FIFO not in result["policies"].values()
        )


def test_normal_process_scheduling_only_shortens_the_gil_switch_interval_and_freezes(monkeypatch):
    import gc
    import sys

    calls = []
    monkeypatch.setattr(sys, "setswitchinterval", lambda value: calls.append(value))
    monkeypatch.setattr(gc, "freeze", lambda: calls.append("freeze"))
    monkeypatch.setattr(
        realtime, "request_cpu_wakeup_latency", lambda *a: calls.append("latency request")
    )
    assert realtime.prepare_process(0, Logger()) == "SCHED_OTHER"
    assert calls == [realtime.GIL_SWITCH_INTERVAL_S, "freeze"]
    assert os.sched_getscheduler(0) != os.SCHED_FIFO


def test_a_realtime_process_requests_zero_cpu_wakeup_latency(monkeypatch):
    requests = []
    monkeypatch.setattr("sys.setswitchinterval", lambda value: None)
    monkeypatch.setattr("gc.freeze", lambda: None)
    monkeypatch.setattr(realtime, "set_process_realtime_priority", lambda priority: "")
    monkeypatch.setattr(
        realtime,
        "request_cpu_wakeup_latency",
        lambda latency_us=0: requests.append(latency_us) or "",
    )
    assert realtime.prepare_process(7, Logger()) == "SCHED_FIFO 7, CPU wake-up latency 0 us"
    assert requests == [0]
    monkeypatch.setattr(
        realtime, "request_cpu_wakeup_latency", lambda latency_us=0: "Permission denied"
    )
    logger = Logger()
    assert "no CPU latency request: Permission denied" in realtime.prepare_process(7, logger)
    assert logger.warnings


def test_the_cpu_latency_request_writes_an_int32_and_keeps_the_file_open(tmp_path):
    import struct

    device = tmp_path / "cpu_dma_latency"
    device.write_bytes(b"")
    assert realtime.request_cpu_wakeup_latency(0, str(device)) == ""
    assert struct.unpack("i", device.read_bytes()) == (0,)
    descriptor = realtime._cpu_latency_requests.pop()
    os.fstat(descriptor)  # still open: the request holds until the process exits
    os.close(descriptor)
    assert "No such file" in realtime.request_cpu_wakeup_latency(0, str(tmp_path / "missing"))


def test_a_refused_process_priority_is_reported(monkeypatch):
    monkeypatch.setattr(
        realtime, "set_process_realtime_priority", lambda priority: "not permitted here"
    )
    monkeypatch.setattr("sys.setswitchinterval", lambda value: None)
    monkeypatch.setattr("gc.freeze", lambda: None)
    logger = Logger()
    assert (
        realtime.prepare_process(5, logger)
        == "SCHED_OTHER (SCHED_FIFO 5 refused: not permitted here)"
    )
    assert logger.warnings and "realtime_priority 5" in logger.warnings[0]
