"""ROS for tests: the shared in-process harness (`mfd_msgs_py.harness`), per-test domains, trajectory checks.

Every test gets a ROS domain of its own, reserved machine-wide
(`mfd_msgs_py.domains`), and localhost-only discovery, so test runs on the
same machine (pytest-xdist workers, two CI runs), or a test's leftovers,
never talk to each other.
"""

from __future__ import annotations

import numpy as np

from mfd_model.state import trajectory_difference
from mfd_msgs_py.domains import reserve_domain_id, ros_env  # noqa: F401 -- the tests' import point
from mfd_msgs_py.harness import RosHarness  # noqa: F401 -- the tests' import point

_held = []  # reservations of the running test (conftest releases them after it)


def fresh_domain_id() -> int:
    """A domain id no other process on this machine uses, reserved until the test ends."""
    reservation = reserve_domain_id()
    _held.append(reservation)
    return reservation.domain_id


def release_domains() -> None:
    while _held:
        _held.pop().release()


def assert_records_equal(got, want, atol=1e-9):
    """Two lists of StepRecord, field by field, to `atol` (the trajectory of a run)."""
    diff = trajectory_difference(got, want, atol)
    assert diff is None, diff


def assert_states_equal(a, b, atol=1e-9):
    assert a.step == b.step
    for name in ("n", "buffer", "queue", "release"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=atol, err_msg=name)
    for name in ("requested", "exited", "ev_requested", "connected"):
        assert abs(getattr(a, name) - getattr(b, name)) <= atol, name
