"""Packaging for motpose: a plain pip package that is also an ament_python package for colcon."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "motpose"

setup(
    name=PACKAGE,
    version="0.1.0",
    description="MOTPose multi-object 6-D pose estimation from RGB video, as a ROS 2 node",
    license="Apache-2.0",
    python_requires=">=3.10",
    packages=find_packages(include=["motpose_core", "motpose_core.*", "motpose_ros", "motpose_ros.*"]),
    package_data={"motpose_core": ["assets/*"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.xml")),
        (f"share/{PACKAGE}/config/objects", glob("config/objects/*.yaml")),
        (f"share/{PACKAGE}/models", glob("models/*.pt") + glob("models/*.json")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
    ],
    zip_safe=False,
    entry_points={
        "console_scripts": [
            "motpose = motpose_ros.cli:main",
            "motpose_node = motpose_ros.runtime.node:main",
        ],
    },
)
