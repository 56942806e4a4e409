from setuptools import find_packages, setup

package_name = "mfd_msgs_py"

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
        "setuptools", "numpy"
    ],
    zip_safe=False,
    maintainer="mfd-coordinator maintainers",
    maintainer_email="maintainers@mfd-coordinator.org",
    description=(
        "Versioned JSON message schemas, topic names and QoS profiles of the MFD coordinator suite."
    ),
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
        ],
    },
)
