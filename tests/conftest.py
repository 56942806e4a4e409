"""Suite-wide fixtures."""

import pytest

from ros_harness import release_domains


@pytest.fixture(autouse=True)
def _ros_domains_released():
    """The ROS domain ids a test reserved (`ros_harness.fresh_domain_id`) are given back after it."""
    yield
    release_domains()
