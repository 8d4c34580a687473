"""Taking messages without an executor: the one module of the project that uses rclpy internals.

The cyclic loops run in their own threads and take their messages directly, the way rclpy's
executor does internally (``executors.py``, ``_take_subscription``)::

    with sub.handle:
        msg_info = sub.handle.take_message(sub.msg_type, sub.raw)   # (msg, info) or None

``info`` is a dict with ``source_timestamp`` and ``received_timestamp`` [ns, system clock],
``publication_sequence_number`` and ``reception_sequence_number``; with ``raw=True`` the message
is its serialized bytes (read them with :mod:`iiwa_common.cdr`). Subscriptions used this way are
created with a no-op callback in a :class:`DirectTakeCallbackGroup`, so no executor takes their
messages first. :func:`take_newest` and :func:`take_all` wrap the take; :class:`SubscriptionWaiter`
blocks a thread on an rcl wait set until a message is there.

This code was written against rclpy :data:`WRITTEN_FOR_RCLPY`; :data:`RCLPY_INTERNALS` names what
it relies on, which ``tests/ros/test_direct_take.py`` checks against the installed rclpy.
"""

from __future__ import annotations

from contextlib import ExitStack
from typing import Any

from rclpy.callback_groups import CallbackGroup
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.subscription import Subscription

__all__ = [
    "RCLPY_INTERNALS",
    "WRITTEN_FOR_RCLPY",
    "DirectTakeCallbackGroup",
    "SubscriptionWaiter",
    "take_all",
    "take_newest",
]

#: The version of the ``ros-jazzy-rclpy`` distribution this module was written and tested for.
WRITTEN_FOR_RCLPY = "7.1.6"
#: What this module uses of rclpy beyond its public API, by owner: a subscription's ``handle``
#: (the ``_rclpy.Subscription``, a context manager that keeps it alive), ``msg_type`` and ``raw``;
#: the handle's ``take_message(msg_type, raw)``, which gives ``(msg, info)`` or None; an rcl
#: ``WaitSet(subscriptions, guards, timers, clients, services, events, context.handle)`` that
#: waits without the GIL; the executor's ``_take_subscription``, which the takes mirror, and its
#: ``can_execute``, which skips the entities whose callback group refuses them.
RCLPY_INTERNALS: dict[str, tuple[str, ...]] = {
    "rclpy.subscription.Subscription": ("handle", "msg_type", "raw"),
    "_rclpy.Subscription": ("take_message", "__enter__", "__exit__"),
    "_rclpy.WaitSet": ("__init__", "clear_entities", "add_subscription", "wait"),
    "rclpy.context.Context": ("handle",),
    "rclpy.executors.Executor": ("_take_subscription", "can_execute"),
    "rclpy.callback_groups.CallbackGroup": ("can_execute", "beginning_execution"),
}


class DirectTakeCallbackGroup(CallbackGroup):
    """Callback group no executor waits on or runs: its subscriptions are taken directly.

    Executors gather only entities whose group ``can_execute`` (rclpy ``executors.py``), so a
    subscription in this group costs the executor nothing and its messages stay queued for
    :func:`take_newest` / :func:`take_all`.
    """

    def can_execute(self, entity: Any) -> bool:
        """Refuse: no executor runs this group's entities."""
        return False

    def beginning_execution(self, entity: Any) -> bool:
        """Refuse: no executor runs this group's entities."""
        return False

    def ending_execution(self, entity: Any) -> None:
        """Do nothing: nothing began."""


def take_all(
    sub: Subscription, max_messages: int | None = None
) -> list[tuple[Any, dict[str, Any]]]:
    """Take what ``sub`` has queued, without an executor: ``[(msg, info), ...]``, oldest first.

    ``max_messages`` bounds one call under a flood. Raises ``rclpy.exceptions.InvalidHandle`` if
    the subscription was destroyed.
    """
    taken = []
    with sub.handle:
        while max_messages is None or len(taken) < max_messages:
            msg_info = sub.handle.take_message(sub.msg_type, sub.raw)
            if msg_info is None:
                break
            taken.append(msg_info)
    return taken


def take_newest(sub: Subscription) -> tuple[Any, dict[str, Any]] | None:
    """Drain ``sub`` and return only the newest ``(msg, info)``, or None if nothing was queued."""
    newest = None
    with sub.handle:
        while True:
            msg_info = sub.handle.take_message(sub.msg_type, sub.raw)
            if msg_info is None:
                return newest
            newest = msg_info


class SubscriptionWaiter:
    """Block the calling thread until one of the subscriptions has a message (no executor).

    The wait on an rcl wait set releases the GIL and returns as soon as DDS delivers, or after
    the timeout. Use it from one thread only, and stop that thread before the subscriptions are
    destroyed.
    """

    def __init__(self, sub: Subscription, context: Any, *more: Subscription) -> None:
        self._subs = (sub, *more)
        self._wait_set = _rclpy.WaitSet(len(self._subs), 0, 0, 0, 0, 0, context.handle)

    def wait(self, timeout_s: float) -> None:
        """Return when a subscription has data or after ``timeout_s`` [s]."""
        wait_set = self._wait_set
        wait_set.clear_entities()
        # the handles are held across the wait: no subscription can be destroyed under it
        with ExitStack() as held:
            for sub in self._subs:
                held.enter_context(sub.handle)
                wait_set.add_subscription(sub.handle)
            wait_set.wait(max(0, int(timeout_s * 1e9)))
