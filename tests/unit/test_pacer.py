"""The pacer of the cyclic loops, its timing statistics and the throttled log, on fake clocks.

The fake clock advances by ``read_ns`` at every reading (a busy-wait must end) and by what the
fake sleep is asked for plus its ``oversleep_ns`` (a sleep ends late); a stall is a jump of it.
"""

import numpy as np
import pytest

from iiwa_common.pacer import LoopTiming, Pacer
from iiwa_common.throttled_log import ThrottledLog

PERIOD_NS = 1_000_000
START_NS = 5_000_000_000


class FakeClock:
    def __init__(self, now_ns: int = START_NS, read_ns: int = 100, oversleep_ns: int = 0):
        self.now_ns, self.read_ns, self.oversleep_ns = now_ns, read_ns, oversleep_ns
        self.sleeps_ns: list[int] = []
        self.interrupted = False

    def __call__(self) -> int:
        self.now_ns += self.read_ns
        return self.now_ns

    def sleep(self, seconds: float) -> bool:
        self.sleeps_ns.append(round(seconds * 1e9))
        self.now_ns += round(seconds * 1e9) + self.oversleep_ns
        return self.interrupted


def pacer_on(clock: FakeClock, **kwargs) -> Pacer:
    kwargs.setdefault("max_catch_up", 20)
    return Pacer(PERIOD_NS, clock=clock, sleep=clock.sleep, **kwargs)


def test_ticks_wake_at_their_deadlines_sleeping_until_the_spin_and_busy_waiting_the_rest():
    clock = FakeClock(oversleep_ns=0)
    pacer = pacer_on(clock, spin_ns=200_000)
    start_ns = pacer.start(START_NS)
    for tick in range(5):
        sleep_from_ns = clock.now_ns
        assert pacer.wait()
        deadline_ns = start_ns + tick * PERIOD_NS
        assert (pacer.tick, pacer.deadline_ns) == (tick, deadline_ns)
        # woke at the first clock reading at or after the deadline
        assert deadline_ns <= pacer.wake_ns <= deadline_ns + clock.read_ns
        if tick:  # tick 0 is due at the start: no sleep
            # it slept until spin_ns before the deadline (from the reading after sleep_from_ns)
            assert clock.sleeps_ns[-1] == deadline_ns - 200_000 - (sleep_from_ns + clock.read_ns)
        clock.now_ns += 300_000  # the work of the cycle
    assert len(clock.sleeps_ns) == 4
    assert (pacer.late_ticks, pacer.skipped_ticks, pacer.skipped_now) == (0, 0, 0)
    assert pacer.on_time and pacer.max_lateness_ns <= clock.read_ns


def test_without_a_spin_it_only_sleeps_and_a_late_sleep_shows_as_lateness():
    clock = FakeClock(oversleep_ns=70_000)
    pacer = pacer_on(clock)
    pacer.start()
    assert pacer.wait() and pacer.wait()
    assert pacer.wake_ns - pacer.deadline_ns == 70_000 + clock.read_ns  # no busy-wait made up
    assert pacer.max_lateness_ns == 70_000 + clock.read_ns and pacer.on_time


def test_first_tick_sets_where_the_grid_starts():
    clock = FakeClock()
    pacer = pacer_on(clock)
    pacer.start(START_NS, first_tick=1)
    assert pacer.wait() and (pacer.tick, pacer.deadline_ns) == (1, START_NS + PERIOD_NS)


def test_a_short_stall_runs_the_missed_ticks_back_to_back():
    clock = FakeClock()
    pacer = pacer_on(clock, max_catch_up=20)
    pacer.start(START_NS)
    assert pacer.wait()
    clock.now_ns = START_NS + 5 * PERIOD_NS + 400_000  # a stall: ticks 1..5 are due
    sleeps = len(clock.sleeps_ns)
    ticks = []
    for _ in range(5):
        assert pacer.wait()
        ticks.append((pacer.tick, pacer.deadline_ns, pacer.on_time))
    assert len(clock.sleeps_ns) == sleeps  # no sleep while behind
    # every tick of the grid, each with its own deadline; those a period or more late are late
    assert ticks == [(k, START_NS + k * PERIOD_NS, k == 5) for k in range(1, 6)]
    assert (pacer.late_ticks, pacer.skipped_ticks) == (4, 0)
    assert pacer.max_lateness_ns == 4 * PERIOD_NS + 400_000 + clock.read_ns
    assert pacer.wait() and pacer.tick == 6 and len(clock.sleeps_ns) == sleeps + 1  # on time again


def test_a_long_stall_skips_ahead_to_the_tick_due_now_and_counts_the_skipped_ones():
    clock = FakeClock()
    pacer = pacer_on(clock, max_catch_up=20)
    pacer.start(START_NS)
    assert pacer.wait()
    clock.now_ns = START_NS + 30 * PERIOD_NS + 250_000  # tick 1 is 29 periods late: > 20
    assert pacer.wait()
    assert (pacer.tick, pacer.deadline_ns) == (30, START_NS + 30 * PERIOD_NS)
    assert (pacer.skipped_now, pacer.skipped_ticks, pacer.late_ticks) == (29, 29, 0)
    assert pacer.on_time and pacer.wake_ns - pacer.deadline_ns == 250_000 + clock.read_ns
    assert pacer.wait() and (pacer.tick, pacer.skipped_now, pacer.skipped_ticks) == (31, 0, 29)


def test_exactly_max_catch_up_behind_still_catches_up():
    clock = FakeClock(read_ns=1)
    pacer = pacer_on(clock, max_catch_up=3)
    pacer.start(START_NS)
    assert pacer.wait()
    clock.now_ns = START_NS + 4 * PERIOD_NS  # tick 1 is 3 periods late
    assert pacer.wait() and (pacer.tick, pacer.skipped_ticks) == (1, 0)
    clock.now_ns = START_NS + 9 * PERIOD_NS  # tick 2 is 7 periods late
    assert pacer.wait() and (pacer.tick, pacer.skipped_ticks) == (9, 7)


def test_an_interrupted_sleep_returns_false_and_leaves_the_tick():
    clock = FakeClock()
    pacer = pacer_on(clock)
    pacer.start(START_NS)
    assert pacer.wait()
    clock.interrupted = True
    assert not pacer.wait()
    assert pacer.tick == 0 and pacer.deadline_ns == START_NS


@pytest.mark.parametrize(
    "period_ns, kwargs, match",
    [
        (0, {"max_catch_up": 1}, "period_ns"),
        (PERIOD_NS, {"max_catch_up": -1}, "max_catch_up"),
        (PERIOD_NS, {"max_catch_up": 1, "spin_ns": 2 * PERIOD_NS}, "spin_ns"),
    ],
)
def test_invalid_pacers_are_refused(period_ns, kwargs, match):
    with pytest.raises(ValueError, match=match):
        Pacer(period_ns, **kwargs)


def test_loop_timing_counts_the_periods_over_the_jitter_budget():
    pacer = Pacer(PERIOD_NS, max_catch_up=20)
    pacer.late_ticks, pacer.skipped_ticks = 2, 7  # the summary reports the pacer's counts
    timing = LoopTiming(pacer, window=1 << 10, period_error_budget_ns=200_000)
    late = {10: 300_000, 50: 150_000, 70: 250_000}  # wake-up latencies [ns] of three periods
    wakes = [k * PERIOD_NS + late.get(k, 1_000) for k in range(1, 101)]
    for k, wake in enumerate(wakes, start=1):
        timing.add(k * PERIOD_NS, wake, 50_000)
    values = timing.summary_and_reset()
    errors = np.abs(np.diff(wakes) - PERIOD_NS)
    assert (values["periods"], values["late_periods"], values["skipped_periods"]) == (100, 2, 7)
    assert values["intervals"] == 99
    assert values["period_error_over_budget"] == np.count_nonzero(errors > 200_000) == 4
    assert values["period_error_max_s"] == pytest.approx(0.299e-3)
    assert values["wake_latency_max_s"] == pytest.approx(0.3e-3)
    assert values["cycle_time_p99_s"] == pytest.approx(50e-6)
    assert 0.0 <= values["loop_cpu_share"]
    # the next window holds only what came after: nothing yet
    assert set(timing.summary_and_reset()) == {
        "periods",
        "late_periods",
        "skipped_periods",
        "loop_cpu_share",
    }


def test_loop_timing_leaves_the_interval_across_a_skip_out():
    timing = LoopTiming(Pacer(PERIOD_NS, max_catch_up=0), window=64, period_error_budget_ns=1)
    for k in (1, 2, 3, 10, 11):  # ticks 4..9 skipped
        timing.add(k * PERIOD_NS, k * PERIOD_NS, 10)
    values = timing.summary_and_reset()
    assert values["intervals"] == 3 and values["period_error_max_s"] == 0.0


class Logger:
    def __init__(self):
        self.lines: list[tuple[str, str]] = []

    def info(self, text):
        self.lines.append(("info", text))

    def warning(self, text):
        self.lines.append(("warning", text))

    def error(self, text):
        self.lines.append(("error", text))


def test_throttled_log_says_how_many_of_a_kind_it_suppressed():
    clock = FakeClock(now_ns=0, read_ns=0)
    log = ThrottledLog(Logger(), period_s=1.0, clock=clock)
    log.warning("target", "bad target 0")
    for i in range(1, 4):
        clock.now_ns += 200_000_000
        log.warning("target", f"bad target {i}")
    log.error("loop", "loop failed")  # another kind: not throttled by the first
    clock.now_ns = 1_500_000_000
    log.warning("target", "bad target 4")
    log.warning("target", "bad target 5")
    clock.now_ns = 3_000_000_000
    log.warning("target", "bad target 6")
    assert log._logger.lines == [
        ("warning", "bad target 0"),
        ("error", "loop failed"),
        ("warning", "bad target 4 (and 3 more in the last 1.5 s)"),
        ("warning", "bad target 6 (and 1 more in the last 1.5 s)"),
    ]
