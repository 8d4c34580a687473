"""In-process graphs of the tests in tests/ros: a private Context, one executor, a clean close.

A test's graph subclasses :class:`InProcessGraph`: it makes its nodes in ``build`` on ``self.ctx``
and registers each with :meth:`InProcessGraph.add`; a build that fails closes what it made, so
that no node is left behind for the next tests. :func:`graph_fixture` makes the pytest fixture
that hands graphs out and closes them after the test.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable, Iterable

import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor


class InProcessGraph:
    """Nodes on a private Context, served by one SingleThreadedExecutor."""

    #: how long one :meth:`spin_once` waits for work [s]
    spin_step_s = 0.005
    #: how long :meth:`spin_until` waits by default [s]
    spin_timeout_s = 5.0

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.ctx = Context()
        rclpy.init(context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self._nodes: list[Any] = []
        try:
            self.build(*args, **kwargs)
        except BaseException:
            self.close()
            raise

    def build(self, *args: Any, **kwargs: Any) -> None:
        """Make the graph's nodes (with ``context=self.ctx``) and :meth:`add` them."""
        raise NotImplementedError

    def add(self, node: Any) -> Any:
        """Serve ``node`` by the executor and destroy it on :meth:`close`; returns it."""
        self._nodes.append(node)
        self.executor.add_node(node)
        return node

    def spin_once(self) -> None:
        """One step of :meth:`spin_until`: serve what is ready, waiting ``spin_step_s`` at most."""
        self.executor.spin_once(timeout_sec=self.spin_step_s)

    def spin_until(self, condition: Callable[[], object], timeout_s: float | None = None) -> bool:
        """Spin until ``condition()`` is true (True) or ``timeout_s`` has passed (False)."""
        deadline = time.monotonic() + (self.spin_timeout_s if timeout_s is None else timeout_s)
        while not condition():
            if time.monotonic() > deadline:
                return False
            self.spin_once()
        return True

    def spin_for(self, duration_s: float) -> None:
        """Spin for ``duration_s``."""
        self.spin_until(lambda: False, duration_s)

    def close(self) -> None:
        """Shut the executor down, destroy the nodes (newest first), shut the context down."""
        self.executor.shutdown()
        while self._nodes:
            self._nodes.pop().destroy_node()
        self.ctx.try_shutdown()


class ThreadSpunGraph(InProcessGraph):
    """A graph whose executor a thread of its own spins; :meth:`spin_once` only waits and takes.

    For a node whose loop publishes at a robot's rate: its fast streams are subscribed with
    :meth:`subscribe_streams` (taken directly into ``received``, never spun), the rest (services,
    diagnostics) is served by the thread from :meth:`start_spinning` on.
    """

    def subscribe_streams(self, node: Any, topics: Iterable[tuple[str, type]]) -> None:
        """Subscribe ``(topic, type)`` on ``node`` to take directly: ``streams``, ``received``."""
        from iiwa_common import direct_take, ros_io

        direct = direct_take.DirectTakeCallbackGroup()
        self.streams = {
            topic: node.create_subscription(
                kind, topic, lambda m: None, ros_io.RECORDER_QOS, callback_group=direct
            )
            for topic, kind in topics
        }
        self.received: dict[str, list] = {topic: [] for topic in self.streams}

    def start_spinning(self) -> None:
        """Spin the executor in a daemon thread until the context shuts down."""
        threading.Thread(target=self._spin, daemon=True).start()

    def _spin(self) -> None:
        while self.ctx.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # noqa: BLE001 - the context shut down under the spin
                return

    def take(self) -> None:
        """Take what the streams have queued into ``received``."""
        from iiwa_common import direct_take

        for topic, subscription in self.streams.items():
            self.received[topic].extend(msg for msg, _ in direct_take.take_all(subscription))

    def spin_once(self) -> None:
        time.sleep(self.spin_step_s)  # the spinner thread serves the executor
        self.take()


def graph_fixture(graph_class: type[InProcessGraph]) -> Any:
    """A fixture that gives ``make(*args, **kwargs)`` -> a new ``graph_class``, closed after."""

    @pytest.fixture
    def make() -> Any:
        graphs: list[InProcessGraph] = []

        def make_graph(*args: Any, **kwargs: Any) -> InProcessGraph:
            graphs.append(graph_class(*args, **kwargs))
            return graphs[-1]

        yield make_graph
        for graph in graphs:
            graph.close()

    return make
