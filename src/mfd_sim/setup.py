from glob import glob

from setuptools import find_packages, setup

package_name = "mfd_sim"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    package_data={package_name: ["config/*.yaml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob(package_name + "/config/*.yaml")),
    ],
    install_requires=["setuptools", "numpy", "pyyaml", "pydantic", "mfd_msgs_py"],
    # mfd_sim.sumo: the microscopic simulation (SUMO's binaries, libsumo, its net reader, traci's constants)
    extras_require={"sumo": ["eclipse-sumo", "libsumo", "sumolib", "traci", "matplotlib"]},
    zip_safe=False,
    maintainer="mfd-coordinator maintainers",
    maintainer_email="maintainers@mfd-coordinator.org",
    description="Regional MFD traffic and EV-charging model core and plant simulator node.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "mfd-plant = mfd_sim.cli:main",
            "simulator = mfd_sim.simulator_node:main",
        ],
    },
)
