from glob import glob

from setuptools import find_packages, setup

package_name = "mfd_bringup"

setup(
    name=package_name,
    version="0.2.0",
    packages=find_packages(exclude=["test"]),
    package_data={package_name: ["config/*.yaml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/launch", glob("launch/*.launch.py")),
        ("share/" + package_name + "/config", glob(package_name + "/config/*.yaml")),
    ],
    # the ROS packages of package.xml (rclpy, std_msgs, launch) come from a ROS install or PyPI's ros-jazzy-*
    install_requires=[
        "setuptools", "pyyaml", "mfd_bags", "mfd_coordinator", "mfd_foxglove", "mfd_model", "mfd_msgs_py", "mfd_sim"
    ],
    zip_safe=False,
    maintainer="mfd-coordinator maintainers",
    maintainer_email="maintainers@mfd-coordinator.org",
    description=(
        "Bring-up of the MFD coordinator suite: the launch file, the installed parameter files and mfd-"
        "suite."
    ),
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "mfd-suite = mfd_bringup.suite:main",
            "lifecycle_manager = mfd_bringup.lifecycle_manager:main",
        ],
    },
)
