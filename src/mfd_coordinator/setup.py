from glob import glob

from setuptools import find_packages, setup

package_name = "mfd_coordinator"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/launch", glob("launch/*.launch.py")),
    ],
    install_requires=["setuptools", "numpy", "scipy", "cvxpy", "clarabel", "highspy", "matplotlib", "tqdm", "rosbags"],
    zip_safe=False,
    maintainer="mfd-coordinator maintainers",
    maintainer_email="maintainers@mfd-coordinator.org",
    description=(
        "Convex optimal-control coordinator (LP, rolling horizon) for regional traffic with EV charging, "
        "and its ROS 2 node."
    ),
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "mfd-experiment = mfd_coordinator.experiments.cli:main",
            "mfd-bench = mfd_coordinator.bench:main",
            "mfd-report = mfd_coordinator.experiments.cli:report_main",
            "coordinator = mfd_coordinator.coordinator_node:main",
            "mfd-coordinator = mfd_coordinator.coordinator_node:main",
            "recorder = mfd_coordinator.recorder_node:main",
            "mfd-recorder = mfd_coordinator.recorder_node:main",
            "replay = mfd_coordinator.replay:main",
            "mfd-replay = mfd_coordinator.replay:main",
            "mfd-suite = mfd_coordinator.suite:main",
            "mfd-robustness = mfd_coordinator.robustness:main",
        ],
    },
)
