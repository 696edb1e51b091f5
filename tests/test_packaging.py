"""The package as ROS tools see it, and the node's parameter rules that need no DDS (issue 25):
package.xml declares every import, the launch file compiles and agrees with config/node.yaml,
config/node.yaml agrees with the parameter defaults; the input QoS rules, the stamp monitor, the
reset rule, the camera_info size warning and the per-kind warning throttle."""

from __future__ import annotations

import ast
import sys
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import yaml

from motpose_ros.runtime.params import (
    NodeParams,
    ParamError,
    apply_updates,
    check_consistency,
    input_depth,
    input_reliable,
    validate,
)

REPO = Path(__file__).resolve().parent.parent
LAUNCH = REPO / "launch" / "motpose.launch.py"

# Python imports -> their rosdep keys in package.xml
ROSDEP_KEYS = {"numpy": "python3-numpy", "cv2": "python3-opencv", "scipy": "python3-scipy",
               "yaml": "python3-yaml", "tqdm": "python3-tqdm", "torch": "python3-torch",
               "matplotlib": "python3-matplotlib", "pycocotools": "python3-pycocotools",
               "trimesh": "python3-trimesh-pip", "pybullet": "python3-pybullet-pip",
               "rosbags": "python3-rosbags-pip"}


def _imports(paths: list[Path]) -> set[str]:
    """Top-level names of every module imported by these files (lazy imports in functions included)."""
    names: set[str] = set()
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names.update(a.name.split(".")[0] for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
    return names


def _modules(paths: list[Path]) -> set[str]:
    """Dotted names of every absolute import in these files (`from a.b import c` gives a.b and a.b.c)."""
    names: set[str] = set()
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module)
                names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def test_imports_go_one_way_core_runtime_offline():
    core = _modules([*REPO.glob("motpose_core/**/*.py")])
    runtime = _modules([*REPO.glob("motpose_ros/runtime/*.py")])
    offline = _modules([*REPO.glob("motpose_ros/offline/**/*.py")])
    assert "motpose_ros.runtime.pipeline" in offline and "motpose_core.catalog" in runtime  # scan sees them
    assert sorted(m for m in core if m.split(".")[0] == "motpose_ros") == []
    assert sorted(m for m in runtime if m.startswith("motpose_ros.offline")) == []


def _declared() -> set[str]:
    root = ET.parse(REPO / "package.xml").getroot()
    return {e.text.strip() for e in root if e.tag in ("depend", "exec_depend") and e.text}


def test_package_xml_declares_every_import():
    sources = [*REPO.glob("motpose_ros/**/*.py"), *REPO.glob("motpose_core/**/*.py"), LAUNCH]
    third_party = {n for n in _imports(sources)
                   if n not in sys.stdlib_module_names and n not in ("motpose_core", "motpose_ros")}
    assert {"rclpy", "rcl_interfaces", "torch", "tf2_msgs", "launch_ros"} <= third_party  # the scan sees them
    declared = _declared()
    missing = sorted(ROSDEP_KEYS.get(n, n) for n in third_party if ROSDEP_KEYS.get(n, n) not in declared)
    assert missing == [], f"package.xml lacks {missing}"


def _node_yaml() -> dict:
    return yaml.safe_load((REPO / "config" / "node.yaml").read_text())["/**"]["ros__parameters"]


def test_node_yaml_holds_every_parameter_with_its_default():
    values = _node_yaml()
    defaults = NodeParams()
    assert set(values) == set(NodeParams.__dataclass_fields__)
    for name, value in values.items():
        assert validate(name, value) == getattr(defaults, name), name


def _launch_arguments() -> dict[str, ast.expr]:
    tree = ast.parse(LAUNCH.read_text(), str(LAUNCH))
    args = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "DeclareLaunchArgument":
            name = ast.literal_eval(node.args[0])
            args[name] = next(k.value for k in node.keywords if k.arg == "default_value")
    return args


def test_launch_file_compiles_and_its_defaults_match_node_yaml():
    compile(LAUNCH.read_text(), str(LAUNCH), "exec")
    args = _launch_arguments()
    assert set(args) == {"params_file", "image", "camera_info", "namespace", "node_name", "autostart",
                         "log_level"}
    yaml_values = _node_yaml()
    assert ast.literal_eval(args["autostart"]) == str(yaml_values["autostart"]).lower()
    from motpose_ros.runtime.node import NODE_NAME

    assert ast.literal_eval(args["node_name"]) == NODE_NAME
    assert ast.literal_eval(args["image"]) == "image"
    assert ast.literal_eval(args["camera_info"]) == "camera_info"
    # the params file defaults to the installed config/node.yaml
    params_default = ast.unparse(args["params_file"])
    assert "FindPackageShare('motpose')" in params_default and "'config', 'node.yaml'" in params_default
    text = LAUNCH.read_text()
    assert "LifecycleNode(" in text and 'executable="motpose_node"' in text
    for use in ('LaunchConfiguration("params_file")', '{"autostart": LaunchConfiguration("autostart")}',
                '("image", LaunchConfiguration("image"))',
                '("camera_info", LaunchConfiguration("camera_info"))',
                'namespace=LaunchConfiguration("namespace")', 'name=LaunchConfiguration("node_name")'):
        assert use in text, use


def test_setup_py_installs_the_launch_file():
    assert '(f"share/{PACKAGE}/launch", glob("launch/*.launch.py"))' in (REPO / "setup.py").read_text()


# ---- input QoS ----------------------------------------------------------------------------------------


def test_auto_qos_follows_the_mode():
    live, lossless = NodeParams(), NodeParams(lossless=True)
    assert (live.qos_reliability, live.qos_depth) == ("auto", 0)
    assert input_depth(live) == 5 and input_depth(lossless) == lossless.queue_limit == 100
    assert input_reliable(lossless) and input_reliable(lossless, publishers_reliable=False)
    assert not input_reliable(live)  # no publisher known: best effort matches every publisher
    assert input_reliable(live, publishers_reliable=True) and not input_reliable(live, False)
    explicit = NodeParams(qos_reliability="best_effort", qos_depth=3)
    assert not input_reliable(explicit, True) and input_depth(explicit) == 3
    assert input_depth(NodeParams(lossless=True, qos_depth=40)) == 40


def test_lossless_refuses_a_lossy_qos():
    with pytest.raises(ParamError, match="lossless: true contradicts qos_reliability: best_effort"):
        check_consistency(NodeParams(lossless=True, qos_reliability="best_effort"))
    with pytest.raises(ParamError, match="needs qos_depth 0"):
        check_consistency(NodeParams(lossless=True, qos_depth=9))
    assert check_consistency(NodeParams(lossless=True, qos_reliability="reliable", qos_depth=10))
    # the same on an update while inactive (the old values stay with the caller)
    with pytest.raises(ParamError, match="contradicts"):
        apply_updates(NodeParams(lossless=True), {"qos_reliability": "best_effort"}, active=False)


def test_precision_is_validated_and_not_runtime_changeable():
    assert NodeParams().precision == "auto"
    assert [validate("precision", v) for v in ("auto", "fp32", "bf16")] == ["auto", "fp32", "bf16"]
    for bad in ("half", "fp16", "BF16", 16):
        with pytest.raises(ParamError, match="precision must be"):
            validate("precision", bad)
    with pytest.raises(ParamError, match="precision cannot change while the node is active"):
        apply_updates(NodeParams(), {"precision": "fp32"}, active=True)
    assert apply_updates(NodeParams(), {"precision": "fp32"}, active=False).precision == "fp32"


def test_pipeline_runs_at_the_asked_precision(random_tiny_checkpoint):
    from motpose_core.catalog import load_catalog
    from motpose_ros.runtime.pipeline import FramePipeline

    for precision in ("fp32", "bf16"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # bf16 on a CPU without bf16 units: emulated, with a warning
            pipeline = FramePipeline(NodeParams(checkpoint=str(random_tiny_checkpoint), precision=precision),
                                     load_catalog())
        assert pipeline.predictor.precision == precision
        pipeline.process(_Header(0.0), np.zeros((48, 64, 3), np.uint8), [])


def test_pipeline_runs_an_export_at_its_recorded_precision_unless_told_otherwise(random_tiny_checkpoint,
                                                                                   tmp_path):
    from motpose_core.catalog import load_catalog
    from motpose_core.export import export_checkpoint
    from motpose_ros.runtime.pipeline import FramePipeline

    exported = export_checkpoint(random_tiny_checkpoint, tmp_path / "ship.pt", precision="bf16")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # bf16 on a CPU without bf16 units: emulated, with a warning
        recorded = FramePipeline(NodeParams(checkpoint=str(exported)), load_catalog())
        asked = FramePipeline(NodeParams(checkpoint=str(exported), precision="fp32"), load_catalog())
    assert recorded.predictor.precision == "bf16" and asked.predictor.precision == "fp32"
    recorded.process(_Header(0.0), np.zeros((48, 64, 3), np.uint8), [])


def test_duplicate_iou_is_the_predictors_validated_and_runtime_changeable(random_tiny_checkpoint):
    from motpose_core.catalog import load_catalog
    from motpose_core.model.postprocess import DUPLICATE_IOU
    from motpose_ros.runtime.pipeline import FramePipeline

    assert NodeParams().duplicate_iou == DUPLICATE_IOU  # the node's default is the predictor's
    assert validate("duplicate_iou", 1) == 1.0 and validate("duplicate_iou", 0.5) == 0.5
    for bad in (0.0, -0.1, 1.01, float("nan"), True, "0.5"):
        with pytest.raises(ParamError, match="duplicate_iou must be"):
            validate("duplicate_iou", bad)
    assert apply_updates(NodeParams(), {"duplicate_iou": 0.5}, active=True).duplicate_iou == 0.5
    params = NodeParams(checkpoint=str(random_tiny_checkpoint), duplicate_iou=0.6)
    pipeline = FramePipeline(params, load_catalog())
    assert pipeline.predictor.duplicate_iou == 0.6
    pipeline.update({"duplicate_iou": 0.4})
    assert pipeline.predictor.duplicate_iou == 0.4


def test_known_objects_refuses_a_plain_string_and_publish_tf_is_a_bool():
    with pytest.raises(ParamError, match="got the string 'cracker_box'"):
        validate("known_objects", "cracker_box")
    assert validate("known_objects", ["cracker_box", "10"]) == ("cracker_box", "10")
    assert validate("known_objects", [3, 4]) == ("3", "4")
    assert validate("publish_tf", True) is True and NodeParams().publish_tf is False
    with pytest.raises(ParamError, match="publish_tf must be true or false"):
        validate("publish_tf", "yes")


# ---- stamps, reset rule, warnings -------------------------------------------------------------------


def _ns(seconds: float) -> int:
    return round(seconds * 1e9)


def test_stream_monitor_estimates_the_period_and_the_lost_frames():
    from motpose_ros.runtime.pipeline import StreamMonitor

    m = StreamMonitor()
    assert [m.observe(_ns(i / 30), "cam") for i in range(4)] == [0, 0, 0, 0]
    assert m.period_s == pytest.approx(1 / 30)
    assert m.observe(_ns(6 / 30), "cam") == 2 and m.lost == 2  # frames 4 and 5 missing
    assert m.observe(_ns(6 / 30 + 60.0), "cam") == 0  # a pause of the stream, not 1,800 lost frames
    assert m.observe(_ns(1.0), "cam") == 0 and m.observe(_ns(1.0), "other") == 0  # backwards, new frame_id
    assert m.lost == 2


@pytest.mark.parametrize(("kept_fraction", "at_least"), [(0.7, 0.95), (0.25, 0.6)])
def test_stream_monitor_finds_the_period_when_many_frames_are_lost(kept_fraction, at_least):
    """0.25: 3/4 of a 30 Hz stream lost, as with the old default QoS; stamps with 2 ms of jitter."""
    from motpose_ros.runtime.pipeline import StreamMonitor

    rng = np.random.default_rng(1)
    kept = np.flatnonzero(rng.random(600) < kept_fraction)
    m = StreamMonitor()
    for i, jitter in zip(kept, rng.normal(0.0, 0.002, kept.size), strict=True):
        m.observe(_ns(i / 30 + jitter), "cam")
    assert m.period_s == pytest.approx(1 / 30, rel=0.1)
    lost = kept[-1] - kept[0] + 1 - kept.size
    # an estimate: the first spacings overestimate the period until single spacings fill the history
    assert at_least * lost <= m.lost <= 1.1 * lost


class _Header:
    def __init__(self, seconds: float, frame_id: str = "cam") -> None:
        ns = _ns(seconds)

        class Stamp:
            sec, nanosec = ns // 1_000_000_000, ns % 1_000_000_000

        self.stamp, self.frame_id = Stamp(), frame_id


def test_pipeline_reset_allows_the_gap_the_caller_explains(random_tiny_checkpoint):
    from motpose_core.catalog import load_catalog
    from motpose_ros.runtime.pipeline import FramePipeline

    resets = []
    pipeline = FramePipeline(NodeParams(checkpoint=str(random_tiny_checkpoint), max_gap_s=0.5),
                             load_catalog(), on_reset=resets.append)
    img = np.zeros((48, 64, 3), np.uint8)
    pipeline.process(_Header(0.0), img, [])
    pipeline.process(_Header(0.667), img, [], allowed_gap_s=2.5 / 3)  # a 3 Hz stream lost a frame
    assert resets == [] and pipeline.predictor.frames_in_window == 2
    pipeline.process(_Header(1.334), img, [])  # the same gap without the allowance: reset
    assert resets == ["gap of 0.667 s exceeds max_gap_s 0.5"]
    pipeline.process(_Header(3.0), img, [], allowed_gap_s=0.833)
    assert resets[-1] == "gap of 1.666 s exceeds max_gap_s 0.5 and the 0.833 s the frame rate explains"


def test_camera_info_of_another_size_is_reported_once_per_pair_of_sizes(random_tiny_checkpoint):
    from ros_helpers import TINY_K, camera_info_msg

    from motpose_core.catalog import load_catalog
    from motpose_ros.runtime.pipeline import FramePipeline

    rescaled = []
    pipeline = FramePipeline(NodeParams(checkpoint=str(random_tiny_checkpoint)), load_catalog(),
                             on_rescale=lambda a, b: rescaled.append((a, b)))
    pipeline.set_camera_info(camera_info_msg(np.array(TINY_K), 128, 96))
    for i in range(3):
        result = pipeline.process(_Header(i * 0.1), np.zeros((48, 64, 3), np.uint8), [])
    assert rescaled == [((128, 96), (64, 48))]
    np.testing.assert_allclose(result.K[0, 0], TINY_K[0][0] / 2)
    pipeline.process(_Header(0.4), np.zeros((24, 32, 3), np.uint8), [])
    assert rescaled[-1] == ((128, 96), (32, 24))


def test_warnings_are_throttled_per_kind():
    pytest.importorskip("rclpy")
    from motpose_ros.runtime.node import WarnThrottle

    throttle = WarnThrottle(period_s=60.0)
    size = WarnThrottle.kind_of("image skipped: wrong data size for rgb8 64x48 with step 192: got 9")
    other_size = WarnThrottle.kind_of("image skipped: wrong data size for rgb8 32x24 with step 96: got 5")
    encoding = WarnThrottle.kind_of("image skipped: unknown image encoding 'bayer'")
    assert size == other_size != encoding
    assert [throttle.ready(k) for k in (size, encoding, other_size, encoding)] == [True, True, False, False]
