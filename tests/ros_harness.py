"""In-process ROS for tests: an own Context per test, a unique domain, bounded spins.

Every test gets a ROS domain of its own, reserved machine-wide
(`mfd_msgs_py.domains`), and localhost-only discovery, so test runs on the
same machine (pytest-xdist workers, two CI runs), or a test's leftovers,
never talk to each other.
"""

from __future__ import annotations

import os
import time

import numpy as np

from mfd_msgs_py.domains import reserve_domain_id

_held = []  # reservations of the running test (conftest releases them after it)


def fresh_domain_id() -> int:
    """A domain id no other process on this machine uses, reserved until the test ends."""
    reservation = reserve_domain_id()
    _held.append(reservation)
    return reservation.domain_id


def release_domains() -> None:
    while _held:
        _held.pop().release()


def ros_env(domain_id: int) -> dict:
    env = dict(os.environ)
    env.update(ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1")
    return env


class RosHarness:
    def __init__(self):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        self.context = Context()
        self._domain = reserve_domain_id()
        self.domain_id = self._domain.domain_id
        # no signal handlers: pytest keeps its own Ctrl-C
        rclpy.init(context=self.context, domain_id=self.domain_id, signal_handler_options=SignalHandlerOptions.NO)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.nodes = []

    def add(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def node(self, name: str):
        import rclpy

        return self.add(rclpy.create_node(name, context=self.context))

    def spin_until(self, done, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if done():
                return True
            self.executor.spin_once(timeout_sec=0.02)
        return done()

    def spin_for(self, seconds: float) -> None:
        self.spin_until(lambda: False, seconds)

    def close(self) -> None:
        import rclpy

        for n in reversed(self.nodes):
            close = getattr(n, "close", None)
            if close is not None:
                close()
            self.executor.remove_node(n)
            n.destroy_node()
        self.executor.shutdown()
        rclpy.shutdown(context=self.context)
        self._domain.release()


def assert_records_equal(got, want, atol=1e-9):
    """Two lists of StepRecord, field by field, to `atol` (the trajectory of a run)."""
    assert len(got) == len(want)
    for a, b in zip(got, want):
        assert a.step == b.step
        for name in ("demand", "admitted", "exited", "transferred", "connected", "released", "in_network",
                     "in_buffers", "in_queues", "on_chargers"):
            assert abs(getattr(a, name) - getattr(b, name)) <= atol, (a.step, name)
        for name in ("density", "queue", "charging"):
            np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=atol,
                                       err_msg=f"{a.step} {name}")


def assert_states_equal(a, b, atol=1e-9):
    assert a.step == b.step
    for name in ("n", "buffer", "queue", "release"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=atol, err_msg=name)
    for name in ("requested", "exited", "ev_requested", "connected"):
        assert abs(getattr(a, name) - getattr(b, name)) <= atol, name
