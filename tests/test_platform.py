"""The package skeleton: package.xml, setup.py data files, CLI table, vision_msgs field layout."""

from __future__ import annotations

import ast
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from motpose_ros.cli import COMMANDS

EXEC_DEPENDS = {"rclpy", "sensor_msgs", "geometry_msgs", "std_msgs", "visualization_msgs",
                "diagnostic_msgs", "vision_msgs"}

# The Jazzy vision_msgs 4.1.1 layout (../shared/reference/ros-interfaces.md), as rosidl names types.
VISION_MSGS_LAYOUT = {
    "Point2D": {"x": "double", "y": "double"},
    "Pose2D": {"position": "vision_msgs/Point2D", "theta": "double"},
    "BoundingBox2D": {"center": "vision_msgs/Pose2D", "size_x": "double", "size_y": "double"},
    "BoundingBox3D": {"center": "geometry_msgs/Pose", "size": "geometry_msgs/Vector3"},
    "ObjectHypothesis": {"class_id": "string", "score": "double"},
    "ObjectHypothesisWithPose": {"hypothesis": "vision_msgs/ObjectHypothesis",
                                 "pose": "geometry_msgs/PoseWithCovariance"},
    "Detection2D": {"header": "std_msgs/Header", "results": "sequence<vision_msgs/ObjectHypothesisWithPose>",
                    "bbox": "vision_msgs/BoundingBox2D", "id": "string"},
    "Detection2DArray": {"header": "std_msgs/Header", "detections": "sequence<vision_msgs/Detection2D>"},
    "Detection3D": {"header": "std_msgs/Header", "results": "sequence<vision_msgs/ObjectHypothesisWithPose>",
                    "bbox": "vision_msgs/BoundingBox3D", "id": "string"},
    "Detection3DArray": {"header": "std_msgs/Header", "detections": "sequence<vision_msgs/Detection3D>"},
    "VisionClass": {"class_id": "uint16", "class_name": "string"},
    "LabelInfo": {"header": "std_msgs/Header", "class_map": "sequence<vision_msgs/VisionClass>",
                  "threshold": "float"},
    "VisionInfo": {"header": "std_msgs/Header", "method": "string", "database_location": "string",
                   "database_version": "int32"},
    "BoundingBox2DArray": {"header": "std_msgs/Header", "boxes": "sequence<vision_msgs/BoundingBox2D>"},
    "BoundingBox3DArray": {"header": "std_msgs/Header", "boxes": "sequence<vision_msgs/BoundingBox3D>"},
    "Classification": {"header": "std_msgs/Header", "results": "sequence<vision_msgs/ObjectHypothesis>"},
}


def test_package_xml_is_format3_ament_python(repo_root):
    root = ET.parse(repo_root / "package.xml").getroot()
    assert root.get("format") == "3"
    assert root.findtext("name") == "motpose"
    assert root.find("export/build_type").text == "ament_python"
    assert {e.text for e in root.findall("exec_depend")} >= EXEC_DEPENDS


def test_setup_py_installs_what_colcon_needs(repo_root):
    tree = ast.parse((repo_root / "setup.py").read_text())
    text = ast.unparse(tree)
    for needle in ("resource/{PACKAGE}", "package.xml", "config/*.yaml", "motpose = motpose_ros.cli:main",
                   "motpose_node = motpose_ros.runtime.node:main"):
        assert needle in text, needle
    assert (repo_root / "resource" / "motpose").is_file()
    assert "$base/lib/motpose" in (repo_root / "setup.cfg").read_text()


def test_cli_modules_exist_and_define_the_protocol():
    import importlib.util

    for name, (module, _) in COMMANDS.items():
        spec = importlib.util.find_spec(module)
        assert spec is not None, f"command {name}: module {module} missing"
        source = Path(spec.origin).read_text()
        assert "def add_arguments(" in source and "def run(" in source, module


def test_cli_help_lists_commands():
    out = subprocess.run([sys.executable, "-m", "motpose_ros.cli", "--help"], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0
    for name in COMMANDS:
        assert name in out.stdout


def test_cli_unknown_command_fails():
    out = subprocess.run([sys.executable, "-m", "motpose_ros.cli", "frobnicate"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode != 0
    assert "invalid choice" in out.stderr


@pytest.mark.parametrize("name", sorted(VISION_MSGS_LAYOUT))
def test_vision_msgs_field_layout(name):
    import vision_msgs.msg

    cls = getattr(vision_msgs.msg, name)
    assert cls.get_fields_and_field_types() == VISION_MSGS_LAYOUT[name]
