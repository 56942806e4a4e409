from setuptools import find_packages, setup

package_name = "mfd_coordinator"

setup(
    name=package_name,
    version="0.2.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    # the ROS packages of package.xml (rclpy, std_msgs, launch) come from a ROS install or PyPI's ros-jazzy-*
    install_requires=[
        "setuptools", "numpy", "scipy", "cvxpy", "clarabel", "highspy", "mfd_model", "mfd_msgs_py"
    ],
    zip_safe=False,
    maintainer="mfd-coordinator maintainers",
    maintainer_email="maintainers@mfd-coordinator.org",
    description=(
        "Convex optimal-control coordinator (LP, rolling horizon) for regional traffic with EV charging,"
        " and its ROS 2 node."
    ),
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "coordinator = mfd_coordinator.ros.coordinator_node:main",
        ],
    },
)
