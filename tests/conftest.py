"""Suite-wide fixtures."""

import pytest

from ros_harness import RosHarness, release_domains


@pytest.fixture(autouse=True)
def _ros_domains_released():
    """The ROS domain ids a test reserved (`ros_harness.fresh_domain_id`) are given back after it."""
    yield
    release_domains()


@pytest.fixture
def ros():
    """An in-process ROS harness of the test's own (a context on a reserved domain), closed after it."""
    h = RosHarness()
    yield h
    h.close()
