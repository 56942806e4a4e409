from glob import glob

from setuptools import find_packages, setup

package_name = "mfd_model"

setup(
    name=package_name,
    version="0.2.0",
    packages=find_packages(exclude=["test"]),
    package_data={package_name: ["config/*.yaml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob(package_name + "/config/*.yaml")),
    ],
    # the ROS packages of package.xml (rclpy, std_msgs, launch) come from a ROS install or PyPI's ros-jazzy-*
    install_requires=[
        "setuptools", "numpy", "pyyaml", "pydantic", "mfd_msgs_py"
    ],
    zip_safe=False,
    maintainer="mfd-coordinator maintainers",
    maintainer_email="maintainers@mfd-coordinator.org",
    description=(
        "The regional MFD traffic and EV-charging model: network files, MFD and boundary laws, demand, "
        "the plant command, state types, metrics and the run loop (no ROS)."
    ),
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
        ],
    },
)
