from setuptools import find_packages, setup

package_name = "mfd_experiments"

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
        "setuptools", "numpy", "scipy", "pyyaml", "matplotlib", "tqdm", "dask", "distributed",
        "mfd_bringup", "mfd_coordinator", "mfd_model", "mfd_msgs_py", "mfd_sim"
    ],
    extras_require={"sumo": ["mfd_sim[sumo]"]},
    zip_safe=False,
    maintainer="mfd-coordinator maintainers",
    maintainer_email="maintainers@mfd-coordinator.org",
    description=(
        "Experiments and tools of the MFD coordinator: the case study (mfd-experiment, mfd-report), SUMO"
        " runs (mfd-sumo), the solver benchmark (mfd-bench) and the fault runs (mfd-robustness)."
    ),
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "mfd-experiment = mfd_experiments.cli:main",
            "mfd-report = mfd_experiments.cli:report_main",
            "mfd-sumo = mfd_experiments.sumo_cli:main",
            "mfd-bench = mfd_experiments.bench:main",
            "mfd-robustness = mfd_experiments.robustness.cli:main",
        ],
    },
)
