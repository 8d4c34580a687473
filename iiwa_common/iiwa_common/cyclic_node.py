"""The base of the nodes whose work runs in a cyclic loop thread, and the ``main`` they share.

A :class:`CyclicNode` builds its publishers and subscriptions, then calls
:meth:`CyclicNode.start_loop` with the function of one cycle. The loop thread runs that function
until the node is destroyed, the context shuts down or the node calls :meth:`CyclicNode.finish`;
the executor serves only the slow things (parameters, services, diagnostics timers).

One policy for loops that fail, in every node:

* A cycle that raises is counted (:attr:`CyclicNode.loop_errors`), logged as an ERROR (throttled,
  :class:`~iiwa_common.throttled_log.ThrottledLog`) and shown as ERROR in the next diagnostics
  report (:meth:`CyclicNode.publish_status`); the loop goes on with the next cycle.
* A loop that dies (an exception outside a cycle: in :meth:`CyclicNode.loop_begin`,
  :meth:`CyclicNode.loop_end`, or one that is no ``Exception``) logs an ERROR saying so, shows as
  ERROR in the diagnostics, and ends the node: :func:`run_node` returns 1.
* Only a stop (:meth:`CyclicNode.destroy_node`, :meth:`CyclicNode.finish`) or a shutdown of the
  context ends a loop quietly: a cycle that raises then is not counted (the node is going away
  under it). :meth:`CyclicNode.loop_end` runs in every case; if it raises, the loop died.
"""

from __future__ import annotations

import signal
import sys
import threading
from typing import Any, Callable

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.signals import SignalHandlerOptions
from rclpy.subscription import Subscription

from . import direct_take, ros_io
from .realtime import prepare_loop_thread, prepare_process
from .throttled_log import ThrottledLog

__all__ = ["CyclicNode", "run_node"]


class CyclicNode(Node):
    """An rclpy node with one loop thread of its own.

    Parameters
    ----------
    node_name : str
    **kwargs : forwarded to :class:`rclpy.node.Node` (``context=``, ``parameter_overrides=``, ...).

    Attributes
    ----------
    config : object
        The configuration in force (the frozen dataclass of the node's parameters); a subclass
        sets ``_config``, or overrides the property.
    loop_log : ThrottledLog
        The loop's warnings and errors (use it from the loop thread only).
    loop_errors : int
        Cycles that raised; ``last_loop_error`` says how the last one did.
    loop_scheduling, loop_timer_slack : str
        How the loop thread runs (set by it; for the diagnostics).
    realtime_priority : int or None
        As given to :meth:`start_loop`.
    finished : threading.Event
        Set when the loop thread has ended, for whatever reason.
    exit_code : int or None
        What :func:`run_node` returns: as given to :meth:`finish`, 1 if the loop died, None while
        it runs or after a stop (:func:`run_node` then returns 0).
    """

    def __init__(self, node_name: str, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self._config: Any = None
        self.loop_log = ThrottledLog(self.get_logger())
        self.loop_errors = 0
        self.last_loop_error = ""
        self.loop_scheduling = "starting"
        self.loop_timer_slack = "default"
        self.realtime_priority: int | None = None
        self.finished = threading.Event()
        self.exit_code: int | None = None
        self._loop_name = "loop"
        self._loop_thread: threading.Thread | None = None
        self._join_timeout_s = 2.0
        self._stop = threading.Event()
        self._death = ""  # why the loop died; '' while it has not
        self._reported_loop_errors = 0
        self._direct_group = direct_take.DirectTakeCallbackGroup()
        # triggered when the loop ends: wakes an executor blocked in run_node
        self._finished_guard = self.create_guard_condition(_ignore)

    @property
    def config(self) -> Any:
        """The configuration in force."""
        return self._config

    # ------------------------------------------------------------------ set-up
    def create_direct_subscription(
        self, msg_type: type, topic: str, qos: QoSProfile | int, *, raw: bool = False
    ) -> Subscription:
        """Subscribe for the loop: no executor serves the subscription, the loop takes from it.

        See :func:`~iiwa_common.direct_take.take_newest`,
        :func:`~iiwa_common.direct_take.take_all` and
        :class:`~iiwa_common.direct_take.SubscriptionWaiter`. ``raw=True`` takes the serialized
        bytes.
        """
        return self.create_subscription(
            msg_type, topic, _ignore, qos, callback_group=self._direct_group, raw=raw
        )

    def start_loop(
        self,
        cycle: Callable[[], object],
        *,
        name: str,
        realtime_priority: int | None,
        error_pause_s: float = 0.0,
        join_timeout_s: float = 2.0,
    ) -> None:
        """Start the loop thread; call it once, at the end of the subclass's ``__init__``.

        The thread runs :meth:`loop_begin`, then ``cycle()`` until the loop is asked to end, then
        :meth:`loop_end`.

        Parameters
        ----------
        cycle : callable
            One cycle of the loop (it paces itself: waits on a pacer, a subscription, ...).
        name : str
            The loop's name in logs and diagnostics, e.g. ``'command loop'``.
        realtime_priority : int or None
            Scheduling of the loop thread and of the process (``realtime.prepare_loop_thread``
            in the loop thread, ``realtime.prepare_process`` in :func:`run_node`); None: neither.
        error_pause_s : float
            Wait after a cycle that raised [s] (no hot loop on a persistent error).
        join_timeout_s : float
            How long :meth:`stop_loop` waits for the loop thread to end [s].
        """
        if self._loop_thread is not None:
            raise RuntimeError(f"{self.get_name()}: the loop was started already")
        self._loop_name = name
        self.realtime_priority = realtime_priority
        self._join_timeout_s = join_timeout_s
        self._loop_thread = threading.Thread(
            target=self._run_loop,
            args=(cycle, error_pause_s),
            name=f"{self.get_name()}_{name.replace(' ', '_').lower()}",
            daemon=True,
        )
        self._loop_thread.start()

    def log_start(self, *config_fields: str, **settings: object) -> str:
        """Log the node's start line (INFO) and return it; once, at the end of ``__init__``.

        The line names the node, then the configuration that matters as ``key=value`` in the
        order given: the fields ``config_fields`` of :attr:`config` (its parameters: method,
        trigger, rates, ...), then ``settings``; then the scheduling of the loop
        (:meth:`start_loop`'s ``realtime_priority``, before it the configuration's) and the
        resolved names of the node's publishers and subscriptions (rclpy's own ``/rosout`` and
        ``/parameter_events`` left out). Called just before :meth:`start_loop`, it comes before
        anything the loop logs.
        """
        values = {name: getattr(self.config, name) for name in config_fields} | settings
        parts = [f"{key}={value}" for key, value in values.items()]
        priority = self.realtime_priority
        if priority is None:
            priority = getattr(self.config, "realtime_priority", None)
        parts.append(
            f"scheduling=SCHED_FIFO {priority} (requested)" if priority else "scheduling=normal"
        )
        for label, endpoints in (
            ("publishes", self.publishers),
            ("subscribes", self.subscriptions),
        ):
            topics = sorted({e.topic_name for e in endpoints} - _RCLPY_TOPICS)
            if topics:
                parts.append(f"{label} {' '.join(topics)}")
        line = f"{self.get_name()} started: {', '.join(parts)}"
        self.get_logger().info(line)
        return line

    # ------------------------------------------------------------------ hooks (loop thread)
    def loop_begin(self) -> None:
        """Run in the loop thread before the first cycle (may block, may call :meth:`finish`)."""

    def loop_end(self) -> None:
        """Run in the loop thread after the last cycle, whatever ended the loop."""

    # ------------------------------------------------------------------ control
    def finish(self, exit_code: int) -> None:
        """End the loop after this cycle, with ``exit_code`` for :func:`run_node` (0: success)."""
        self.exit_code = exit_code
        self._stop.set()

    @property
    def stopping(self) -> bool:
        """Whether the loop has been asked to end (stop, destroy or :meth:`finish`)."""
        return self._stop.is_set()

    def wait_or_stop(self, timeout_s: float) -> bool:
        """Sleep ``timeout_s`` [s] or until the loop is asked to end; True in the latter case."""
        return self._stop.wait(timeout_s)

    def stop_loop(self) -> None:
        """Ask the loop to end and wait for its thread (at most ``join_timeout_s``); idempotent."""
        self._stop.set()
        thread = self._loop_thread
        if thread is not None and thread.is_alive() and thread is not threading.current_thread():
            thread.join(timeout=self._join_timeout_s)

    def destroy_node(self) -> None:
        """Stop the loop (it uses the node's publishers and subscriptions), then destroy it."""
        self.stop_loop()
        super().destroy_node()

    # ------------------------------------------------------------------ diagnostics
    def loop_health(self, level: str, message: str, values: dict[str, Any]) -> tuple[str, str]:
        """``(level, message)`` of a diagnostics report with the loop's state folded in.

        ERROR if the loop died, or if a cycle raised since the previous call; else ``level`` and
        ``message`` as given. Adds ``loop_errors`` and ``last_loop_error`` to ``values`` once a
        cycle has raised. Call it from one thread (the one that publishes the diagnostics).
        """
        errors = self.loop_errors
        if errors:
            values["loop_errors"] = errors
            values["last_loop_error"] = self.last_loop_error
        thread = self._loop_thread
        if self._death:
            return "ERROR", f"{self._loop_name} died: {self._death}"
        if thread is not None and not thread.is_alive() and not self._stop.is_set():
            return "ERROR", f"{self._loop_name} thread ended"
        if errors != self._reported_loop_errors:
            new = errors - self._reported_loop_errors
            self._reported_loop_errors = errors
            return "ERROR", (
                f"{self._loop_name}: cycles failed since the last report: {new}; "
                f"last: {self.last_loop_error}"
            )
        return level, message

    def publish_status(
        self,
        publisher: Any,
        what: str,
        hardware_id: str,
        level: str,
        message: str,
        values: dict[str, Any],
    ) -> None:
        """Publish a DiagnosticArray of one status, with the loop's state folded in.

        The status is named ``'<node name>: <what>'`` and stamped now; see :meth:`loop_health`.
        """
        level, message = self.loop_health(level, message, values)
        publisher.publish(
            ros_io.diagnostic_array(
                self.get_clock().now().nanoseconds,
                f"{self.get_name()}: {what}",
                hardware_id,
                level,
                message,
                values,
            )
        )

    # ------------------------------------------------------------------ the loop thread
    def _run_loop(self, cycle: Callable[[], object], error_pause_s: float) -> None:
        try:
            if self.realtime_priority is not None:  # per thread: set in the loop thread itself
                self.loop_scheduling, self.loop_timer_slack = prepare_loop_thread(
                    self.realtime_priority, self.get_logger()
                )
            try:
                self.loop_begin()
                self._run_cycles(cycle, error_pause_s)
            finally:
                self.loop_end()
        except BaseException as err:  # noqa: BLE001 - a dying loop must say why, whatever it is
            if self.context.ok():  # else the context shut down under the loop
                self._death = f"{type(err).__name__}: {err}"
                self.exit_code = 1
                self.get_logger().error(f"{self._loop_name} died: {self._death}")
        finally:
            self.finished.set()
            try:
                self._finished_guard.trigger()
            except Exception:  # noqa: BLE001 - destroyed meanwhile (a join that timed out)
                pass

    def _run_cycles(self, cycle: Callable[[], object], error_pause_s: float) -> None:
        stop = self._stop
        while not stop.is_set():
            try:
                cycle()
            except Exception as err:  # noqa: BLE001 - a failing cycle is counted; the loop goes on
                if stop.is_set() or not self.context.ok():
                    return  # the node is being destroyed or the context shut down
                self.loop_errors += 1
                self.last_loop_error = f"{type(err).__name__}: {err}"
                self.loop_log.error("loop_error", f"{self._loop_name}: {self.last_loop_error}")
                if error_pause_s:
                    stop.wait(error_pause_s)


#: Topics every rclpy node has, left out of its start line.
_RCLPY_TOPICS = frozenset({"/rosout", "/parameter_events"})


def _ignore(*_: Any) -> None:
    """Do nothing: callback of the direct subscriptions (never called) and of the loop's end."""


def run_node(
    node_class: Callable[[], CyclicNode],
    name: str,
    args: list[str] | None = None,
    *,
    stop_on_signals: bool = False,
    startup_errors: tuple[type[Exception], ...] = (),
) -> int:
    """Run a cyclic node on a SingleThreadedExecutor (a node's ``main``); return the exit code.

    Ends on Ctrl-C, an external shutdown, or the node's loop ending by itself (it finished, or it
    died: then 1); the node is destroyed (its loop stopped) and the context shut down.

    Parameters
    ----------
    node_class : callable
        Makes the node (its class, with the default name).
    name : str
        The program's name in messages.
    args : list of str, optional
        Command-line arguments for ``rclpy.init``.
    stop_on_signals : bool
        SIGINT and SIGTERM stop the node (its loop ends, :meth:`CyclicNode.loop_end` runs) before
        the context shuts down, instead of rclpy's handlers shutting the context down under the
        loop; the executor then looks for them every 0.1 s.
    startup_errors : tuple of exception types
        Raised by ``node_class`` besides ``ValueError``: ``'<name>: <reason>'`` on stderr and 1.

    Returns
    -------
    int
        1 if the parameters are invalid (``ValueError``: ``'<name>: invalid parameters: <reason>'``
        on stderr) or the loop died; :attr:`CyclicNode.exit_code` if the node finished; else 0.
    """
    stop_requested = threading.Event()
    if stop_on_signals:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, lambda *_: stop_requested.set())
    else:
        rclpy.init(args=args)
    try:
        node = node_class()
    except ValueError as err:
        print(f"{name}: invalid parameters: {err}", file=sys.stderr)
        rclpy.try_shutdown()
        return 1
    except startup_errors as err:
        print(f"{name}: {err}", file=sys.stderr)
        rclpy.try_shutdown()
        return 1
    except KeyboardInterrupt:  # Ctrl-C while the node starts (kernels compile, say)
        rclpy.try_shutdown()
        return 0
    executor: SingleThreadedExecutor | None = None
    try:
        if node.realtime_priority is not None:  # DDS's threads too, not only the loop
            prepare_process(node.realtime_priority, node.get_logger())
        # Ctrl-C during start-up shuts the context down
        if node.context.ok():
            executor = SingleThreadedExecutor(context=node.context)
            executor.add_node(node)
            timeout_s = 0.1 if stop_on_signals else None
            while node.context.ok() and not node.finished.is_set() and not stop_requested.is_set():
                executor.spin_once(timeout_sec=timeout_s)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        _tear_down(node, executor)
    return node.exit_code or 0


def _tear_down(node: CyclicNode, executor: SingleThreadedExecutor | None) -> None:
    """Undo what :func:`run_node` built, users before what they use, whatever interrupts it.

    The loop (it publishes and takes) ends first, then the executor lets go of the node and
    ends, then the node's entities go, then the context.
    """
    steps: list[Callable[[], object]] = [node.stop_loop]
    if executor is not None:
        steps += [lambda: executor.remove_node(node), lambda: executor.shutdown(timeout_sec=1.0)]
    steps += [node.destroy_node, rclpy.try_shutdown]
    for step in steps:
        try:
            step()
        except KeyboardInterrupt:  # a second Ctrl-C: the rest of the teardown all the same
            pass
