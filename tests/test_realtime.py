"""Loop-thread scheduling (iiwa_ik_node.realtime): the timer slack is set per thread, SCHED_FIFO is
applied or refused with the reason, and the loop is told what it runs with."""
import ctypes
import threading


from iiwa_ik_node import realtime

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
    scheduling, slack = in_new_thread(lambda: (realtime.prepare_loop_thread(0, logger),
                                               prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)))
    assert scheduling == "SCHED_OTHER" and slack == realtime.LOOP_TIMER_SLACK_NS
    assert prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0) == slack_before  # this thread untouched
    assert not logger.warnings


def test_a_refused_priority_is_reported_and_the_loop_runs_on(monkeypatch):
    monkeypatch.setattr(realtime, "set_thread_realtime_priority", lambda priority: "not permitted here")
    logger = Logger()
    scheduling = in_new_thread(lambda: realtime.prepare_loop_thread(20, logger))
    assert scheduling == "SCHED_OTHER (SCHED_FIFO 20 refused: not permitted here)"
    assert logger.warnings and "realtime_priority 20" in logger.warnings[0]


def test_an_accepted_priority_is_reported(monkeypatch):
    monkeypatch.setattr(realtime, "set_thread_realtime_priority", lambda priority: "")
    assert in_new_thread(lambda: realtime.prepare_loop_thread(20, Logger())) == "SCHED_FIFO 20"
