"""In-process ROS for tests and supervising tools: own contexts, a reserved domain, bounded spins.

A `RosHarness` owns a ROS context on a domain of its own (reserved
machine-wide, `domains.reserve_domain_id`, unless the caller gives one) with
localhost-only discovery, so runs side by side on one machine (pytest-xdist
workers, two CI runs, a tool beside a test run) never talk to each other.
`add_context(remaps)` adds a second context on the same domain whose nodes
see topics renamed (how a relay is put between two nodes).  Spinning is
always bounded: `spin_until(done, timeout_s)` returns whether `done()` came
true in time.
"""

from __future__ import annotations

import os
import time
from typing import Callable

from .domains import reserve_domain_id


class RosHarness:
    def __init__(self, domain_id: int | None = None):
        import rclpy
        from rclpy.context import Context

        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        self._reservation = reserve_domain_id() if domain_id is None else None
        self.domain_id = self._reservation.domain_id if self._reservation is not None else domain_id
        self.contexts: list = []
        self.executors: list = []
        self.nodes: list = []
        self._rclpy = rclpy
        self._Context = Context
        self.context = self.add_context()

    def add_context(self, remaps: dict[str, str] | None = None):
        """A further context on the same domain (its own executor); `remaps`: topic -> new name for its nodes."""
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        ctx = self._Context()
        args = None
        if remaps:
            args = ["mfd-harness", "--ros-args"]
            for old, new in remaps.items():
                args += ["-r", f"{old}:={new}"]
        # no signal handlers: the caller (pytest, a tool) keeps its own Ctrl-C
        self._rclpy.init(args=args, context=ctx, domain_id=self.domain_id,
                         signal_handler_options=SignalHandlerOptions.NO)
        self.contexts.append(ctx)
        self.executors.append(SingleThreadedExecutor(context=ctx))
        return ctx

    def _executor(self, node):
        return self.executors[self.contexts.index(node.context)]

    def add(self, node):
        self._executor(node).add_node(node)
        self.nodes.append(node)
        return node

    def node(self, name: str, context=None):
        return self.add(self._rclpy.create_node(name, context=context or self.context))

    def remove(self, node) -> None:
        """Destroy `node` without closing it (a crash, as far as the other nodes can tell)."""
        self._executor(node).remove_node(node)
        self.nodes.remove(node)
        node.destroy_node()

    def spin_once(self, timeout_s: float = 0.02) -> None:
        """One callback of the first context (waiting up to `timeout_s`), and any ready in the others."""
        for i, ex in enumerate(self.executors):
            ex.spin_once(timeout_sec=timeout_s if i == 0 else 0.0)

    def spin_until(self, done: Callable[[], bool], timeout_s: float, step_s: float = 0.02) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if done():
                return True
            self.spin_once(step_s)
        return done()

    def spin_for(self, seconds: float, step_s: float = 0.02) -> None:
        self.spin_until(lambda: False, seconds, step_s)

    def close(self) -> None:
        for n in reversed(self.nodes):
            close = getattr(n, "close", None)
            if close is not None:
                close()
            self._executor(n).remove_node(n)
            n.destroy_node()
        self.nodes.clear()
        for ex, ctx in zip(self.executors, self.contexts):
            ex.shutdown()
            self._rclpy.try_shutdown(context=ctx)
        if self._reservation is not None:
            self._reservation.release()
            self._reservation = None
