from setuptools import find_packages, setup

package_name = "mfd_sim"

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
        "setuptools", "numpy", "mfd_model", "mfd_msgs_py"
    ],
    extras_require={"sumo": ["eclipse-sumo", "libsumo", "sumolib", "pyyaml", "matplotlib"]},
    zip_safe=False,
    maintainer="mfd-coordinator maintainers",
    maintainer_email="maintainers@mfd-coordinator.org",
    description=(
        "The plant simulator of the regional network (MFD plant, uncertainty, SUMO microsimulation) and "
        "its ROS 2 node."
    ),
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "mfd-plant = mfd_sim.cli:main",
            "simulator = mfd_sim.simulator_node:main",
        ],
    },
)
