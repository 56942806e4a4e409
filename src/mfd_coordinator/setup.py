from glob import glob

from setuptools import find_packages, setup

package_name = "mfd_coordinator"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    package_data={package_name: ["bringup/config/*.yaml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/launch", glob("launch/*.launch.py")),
        ("share/" + package_name + "/config", glob(package_name + "/bringup/config/*.yaml")),
    ],
    # the field node (the coordinator) needs only these; the rest are extras
    install_requires=["setuptools", "numpy", "scipy", "cvxpy", "clarabel", "highspy"],
    extras_require={
        "bags": ["rosbags"],  # the recorder, replay and mfd-suite
        "experiments": ["matplotlib", "tqdm", "dask", "distributed"],  # mfd-experiment (--executor dask), mfd-report
        "tools": ["rosbags"],  # mfd-bench, mfd-robustness (they start suites)
        "sumo": ["mfd_sim[sumo]", "matplotlib"],  # mfd-sumo
    },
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
            "mfd-sumo = mfd_coordinator.experiments.sumo_cli:main",
            "mfd-bench = mfd_coordinator.tools.bench:main",
            "mfd-report = mfd_coordinator.experiments.cli:report_main",
            "coordinator = mfd_coordinator.ros.coordinator_node:main",
            "recorder = mfd_coordinator.bags.recorder_node:main",
            "mfd-replay = mfd_coordinator.bags.replay:main",
            "mfd-suite = mfd_coordinator.bringup.suite:main",
            "mfd-robustness = mfd_coordinator.tools.robustness.cli:main",
        ],
    },
)
