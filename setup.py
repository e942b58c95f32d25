"""ament_python package megapose_ros: the core method, the message adapters and the ROS 2 node."""
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "megapose_ros"
ROOT = Path(__file__).resolve().parent

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["megapose_core", "megapose_core.*", "msg_adapters", "msg_adapters.*",
                                    "megapose_ros", "megapose_ros.*"]),
    package_data={"megapose_core": ["data/*.npz", "data/*.json", "data/*.md", "data/models/*/*", "data/examples/*/*",
                                    "data/examples/*/*/*", "data/examples/*/*/*/*",
                                    "rendering/shaders/*.vert", "rendering/shaders/*.frag"]},
    include_package_data=True,
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", ["config/pose_node.yaml"]),
        (f"share/{PACKAGE}/launch", ["launch/pose_node.launch.py"]),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="megapose_ros maintainers",
    maintainer_email="maintainers@megapose-ros.invalid",
    description="MegaPose 6D pose estimation and tracking of novel objects for ROS 2 Jazzy",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "pose_node = megapose_ros.pose_node:main",
            "megapose-bench = megapose_ros.bench:main",
            "megapose-eval = megapose_core.cli.evaluate:main",
            "megapose-infer = megapose_core.cli.infer:main",
            "megapose-train = megapose_core.cli.train:main",
            "megapose-demo = megapose_ros.demo:main",
            "megapose-download = megapose_core.cli.download:main",
        ],
    },
)
