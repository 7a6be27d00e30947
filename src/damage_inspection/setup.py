"""ament_python package damage_inspection: the node suite and its ROS-free library."""

from setuptools import find_packages, setup

package_name = "damage_inspection"

NODES = {
    "scan_replayer": "damage_inspection.nodes.scan_replayer:main",
    "cleaner": "damage_inspection.nodes.cleaner:main",
    "feature_fitter": "damage_inspection.nodes.feature_fitter:main",
    "slicer_cwt": "damage_inspection.nodes.slicer_cwt:main",
    "lstm_classifier": "damage_inspection.nodes.lstm_classifier:main",
    "damage_publisher": "damage_inspection.nodes.damage_publisher:main",
    "inspector": "damage_inspection.nodes.inspector:main",
    "cam_planner_client": "damage_inspection.nodes.cam_planner_client:main",
}

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "tests"]),
    package_data={package_name: ["models/*.pt", "models/*.npz", "models/*.json"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        # The node table, parameters, launch file and RViz view, for `ros2 launch` from an
        # install.
        ("share/" + package_name + "/launch", [
            "../../launch_scripts/nodes.yaml",
            "../../launch_scripts/params.yaml",
            "../../launch_scripts/damage_inspection.launch.py",
            "../../launch_scripts/damage_inspection.rviz",
        ]),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="damage_inspection developers",
    maintainer_email="damage-inspection@example.com",
    description="Inline metrology of surface damage on laser-scanned cylinders (ROS 2 Jazzy).",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [f"{name} = {target}" for name, target in NODES.items()]
        + ["damage-inspect = damage_inspection.cli.main:main"],
    },
)
