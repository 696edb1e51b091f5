"""`colcon build` of this package into a temporary workspace, then the installed `motpose_node` started
as a ROS user starts it (`source install/setup.bash`, default parameters) until it is active (issue
25, item 5). The installed copy must find its model, catalogue and params file in the share folder."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("rclpy")
pytest.importorskip("vision_msgs.msg")

from ros_helpers import RosTestContext, isolate_ros_env, lifecycle_state, wait_until

pytestmark = [pytest.mark.ros, pytest.mark.slow]

REPO = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent


def test_colcon_install_runs_the_node_with_default_parameters(tmp_path):
    colcon = BIN / "colcon"
    assert colcon.is_file(), "colcon is missing: make setup installs requirements-colcon.txt"
    ws = tmp_path / "ws"
    env = dict(os.environ, PATH=f"{BIN}{os.pathsep}{os.environ['PATH']}")
    command = [str(colcon), "--log-base", str(ws / "log"), "build", "--base-paths", str(REPO),
               "--packages-select", "motpose", "--build-base", str(ws / "build"),
               "--install-base", str(ws / "install")]
    build = subprocess.run(command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stdout + build.stderr
    share = ws / "install" / "motpose" / "share" / "motpose"
    for installed in ("package.xml", "config/node.yaml", "config/objects/ycbv.yaml",
                      "config/fastdds_large_images.xml", "launch/motpose.launch.py",
                      "models/motpose_lite.pt", "models/trunk_lite.pt", "models/trunk_lite.json"):
        assert (share / installed).is_file(), installed
    executable = ws / "install" / "motpose" / "lib" / "motpose" / "motpose_node"
    assert executable.is_file()

    # the node as a user starts it: sourced workspace, no checkout on PYTHONPATH, run from elsewhere
    node_env = isolate_ros_env(dict(os.environ))
    node_env.pop("PYTHONPATH", None)
    log_path = tmp_path / "node.log"
    with log_path.open("w") as log, RosTestContext("colcon_test_client") as ros:
        node_env["ROS_DOMAIN_ID"] = str(ros.domain_id)
        command = f"source {ws / 'install' / 'setup.bash'} && exec {executable}"
        proc = subprocess.Popen(["bash", "-c", command], cwd=tmp_path, env=node_env, stdout=log,
                                stderr=subprocess.STDOUT)
        try:
            assert wait_until(lambda: lifecycle_state(ros.node, "/motpose_node", 5.0) == "active"
                              or proc.poll() is not None, 120.0), log_path.read_text()
            assert proc.poll() is None, log_path.read_text()
            text = log_path.read_text()
            assert f"loaded {share / 'models' / 'motpose_lite.pt'}" in text, text
            assert f"catalogue {share / 'config' / 'objects' / 'ycbv.yaml'}" in text, text
        finally:
            proc.send_signal(signal.SIGINT)  # a clean shutdown, as NodeProcess.stop
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
    shutil.rmtree(ws, ignore_errors=True)  # the installed model copy is 9 MB
