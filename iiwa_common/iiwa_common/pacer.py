"""Pacing of a cyclic loop on a fixed grid of deadlines, and the loop's timing statistics.

:class:`Pacer` says when each tick of the loop is due and what to do when the loop falls behind;
:class:`LoopTiming` keeps what the ticks measured for a diagnostics report. Both import no rclpy
and take their clocks from the caller, so that they run (and are tested) on a fake clock.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

__all__ = ["Pacer", "LoopTiming"]


class Pacer:
    """Deadlines ``start_ns + tick * period_ns`` of a monotonic clock; catch-up and skip-ahead.

    Parameters
    ----------
    period_ns : int
        The period of the grid [ns], > 0.
    max_catch_up : int
        A loop up to this many periods behind runs the ticks it owes back to back, so that every
        tick of the grid is run; further behind, it skips ahead to the tick due now and counts the
        ticks it skipped (:attr:`skipped_ticks`).
    spin_ns : int
        Sleep until this long before each deadline and busy-wait the rest [ns] (a sleep may end
        late); 0: sleep only.
    clock : callable
        Monotonic time [ns]; ``time.monotonic_ns`` by default.
    sleep : callable
        ``sleep(seconds)``; a true result means the wait was interrupted (``threading.Event.wait``
        of a stop event returns True once it is set). ``time.sleep`` by default.

    Attributes
    ----------
    tick : int
        The tick whose deadline :meth:`wait` returned for last.
    deadline_ns, wake_ns : int
        Its deadline and when the wait returned for it [ns, ``clock``].
    on_time : bool
        Whether that was less than a period after the deadline.
    skipped_now : int
        Ticks skipped just before it (0 unless the loop skipped ahead).
    late_ticks, skipped_ticks : int
        Ticks run a period or more after their deadline, and ticks skipped, since :meth:`start`.
    max_lateness_ns : int
        The largest ``wake_ns - deadline_ns`` since :meth:`start`.

    Notes
    -----
    Not thread-safe: one loop thread calls :meth:`start` and :meth:`wait`; others may read the
    counters.
    """

    def __init__(
        self,
        period_ns: int,
        *,
        max_catch_up: int,
        spin_ns: int = 0,
        clock: Callable[[], int] = time.monotonic_ns,
        sleep: Callable[[float], object] = time.sleep,
    ) -> None:
        if period_ns <= 0:
            raise ValueError(f"{period_ns=} must be > 0")
        if max_catch_up < 0:
            raise ValueError(f"{max_catch_up=} must be >= 0")
        if not 0 <= spin_ns <= period_ns:
            raise ValueError(f"{spin_ns=} must be in [0, {period_ns=}]")
        self.period_ns = period_ns
        self.max_catch_up = max_catch_up
        self.spin_ns = spin_ns
        self._clock = clock
        self._sleep = sleep
        self.start_ns = 0
        self.tick = self.deadline_ns = self.wake_ns = 0
        self.on_time = True
        self.skipped_now = self.late_ticks = self.skipped_ticks = self.max_lateness_ns = 0

    def start(self, start_ns: int | None = None, first_tick: int = 0) -> int:
        """Anchor the grid at ``start_ns`` (now by default) and reset the counters; returns it.

        The next :meth:`wait` is for ``first_tick``, due ``start_ns + first_tick * period_ns``.
        """
        self.start_ns = self._clock() if start_ns is None else start_ns
        self.tick = first_tick - 1
        self.skipped_now = self.late_ticks = self.skipped_ticks = self.max_lateness_ns = 0
        return self.start_ns

    def wait(self) -> bool:
        """Wait for the next tick's deadline and update the attributes; False if interrupted.

        The next tick is the one after :attr:`tick`, or the tick due now if the loop is more than
        ``max_catch_up`` periods behind that one. An interrupted wait (``sleep`` returned true)
        returns at once and leaves the attributes as they were.
        """
        clock, period_ns = self._clock, self.period_ns
        tick = self.tick + 1
        deadline_ns = self.start_ns + tick * period_ns
        wake_ns = clock()
        if deadline_ns - wake_ns > self.spin_ns:
            if self._sleep((deadline_ns - wake_ns - self.spin_ns) * 1e-9):
                return False
            wake_ns = clock()
        while wake_ns < deadline_ns:  # busy-wait the last spin_ns
            wake_ns = clock()
        behind = (wake_ns - deadline_ns) // period_ns
        if behind > self.max_catch_up:  # far behind (a stall): skip ahead instead of a burst
            tick += behind
            deadline_ns += behind * period_ns
            self.skipped_ticks += behind
            self.skipped_now = behind
        else:
            self.skipped_now = 0
        lateness_ns = wake_ns - deadline_ns
        self.on_time = lateness_ns < period_ns
        if not self.on_time:
            self.late_ticks += 1
        if lateness_ns > self.max_lateness_ns:
            self.max_lateness_ns = lateness_ns
        self.tick, self.deadline_ns, self.wake_ns = tick, deadline_ns, wake_ns
        return True


class LoopTiming:
    """Ring buffers of a paced loop's deadlines, wake-up times and cycle times [ns], and its CPU.

    Parameters
    ----------
    pacer : Pacer
        The loop's pacer: its period and its late and skipped counts go into the summary.
    window : int
        Ticks kept for the summary.
    period_error_budget_ns : int
        The summary counts the intervals between wake-ups that miss the period by more.

    Notes
    -----
    Used by the loop thread only (the CPU clock is that of the calling thread).
    """

    def __init__(self, pacer: Pacer, *, window: int, period_error_budget_ns: int) -> None:
        if window < 2:
            raise ValueError(f"{window=} must be >= 2")
        self._pacer = pacer
        self._window = window
        self.period_error_budget_ns = period_error_budget_ns
        self.wake_ns = np.zeros(window, dtype=np.int64)
        self.deadline_ns = np.zeros(window, dtype=np.int64)
        self.cycle_ns = np.zeros(window, dtype=np.int64)
        self.count = 0
        self._reported = 0
        self._cpu_mark = (0, 0)
        self.mark_cpu()

    def mark_cpu(self) -> None:
        """Start the CPU window of the next summary (call it where the loop starts)."""
        self._cpu_mark = (time.thread_time_ns(), time.monotonic_ns())

    def add(self, deadline_ns: int, wake_ns: int, cycle_ns: int) -> None:
        """Record one tick: its deadline, when the loop woke for it and how long its work took."""
        index = self.count % self._window
        self.deadline_ns[index] = deadline_ns
        self.wake_ns[index] = wake_ns
        self.cycle_ns[index] = cycle_ns
        self.count += 1

    def summary_and_reset(self) -> dict[str, float | int]:
        """Summarise the timing of the ticks recorded since the previous call.

        Keys: ``periods`` (ticks recorded in all), ``late_periods`` and ``skipped_periods`` (the
        pacer's counts), ``loop_cpu_share`` (the loop thread's CPU since the previous call, share
        of one core, busy-wait included); with two ticks or more also ``intervals`` (intervals
        between the wake-ups of consecutive ticks), ``period_error_over_budget`` (those missing
        the period by more than the budget) and ``<name>_p50_s``, ``<name>_p99_s``,
        ``<name>_max_s`` [s] of ``period_error`` (|interval - period|), ``wake_latency`` (wake-up
        minus deadline) and ``cycle_time``.
        """
        period_ns, count = self._pacer.period_ns, self.count
        n = min(count - self._reported, self._window - 1)
        self._reported = count
        (cpu_ns, wall_ns), previous = (time.thread_time_ns(), time.monotonic_ns()), self._cpu_mark
        self._cpu_mark = (cpu_ns, wall_ns)
        values: dict[str, float | int] = {
            "periods": count,
            "late_periods": self._pacer.late_ticks,
            "skipped_periods": self._pacer.skipped_ticks,
            "loop_cpu_share": (cpu_ns - previous[0]) / max(1, wall_ns - previous[1]),
        }
        if n < 2:
            return values
        index = np.arange(count - n, count) % self._window
        wake, deadline, cycle = self.wake_ns[index], self.deadline_ns[index], self.cycle_ns[index]
        # consecutive ticks only: the interval across a skip is no period
        intervals = np.diff(wake)[np.diff(deadline) == period_ns]
        # counts, so that a reader can pool windows: the share of periods over the budget is exact
        values["intervals"] = int(intervals.size)
        values["period_error_over_budget"] = int(
            np.count_nonzero(np.abs(intervals - period_ns) > self.period_error_budget_ns)
        )
        for name, samples in (
            ("period_error", np.abs(intervals - period_ns)),
            ("wake_latency", wake - deadline),
            ("cycle_time", cycle),
        ):
            if samples.size:
                p50, p99 = np.percentile(samples, [50, 99])
                values.update(
                    {
                        f"{name}_p50_s": p50 * 1e-9,
                        f"{name}_p99_s": p99 * 1e-9,
                        f"{name}_max_s": float(samples.max()) * 1e-9,
                    }
                )
        return values
