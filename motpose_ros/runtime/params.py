"""The node's parameters: declaration with descriptions, validation with reasons, the input QoS.

`NodeParams` is the validated, immutable view of every parameter. `declare_parameters(node)`
declares them (values from `--params-file config/node.yaml` or `-p name:=value` override the
defaults) and returns the validated set, raising `ParamError(reason)` for a bad value;
`apply_updates(params, changes)` validates a runtime update the same way, so the set-parameters
callback can answer `SetParametersResult(successful=False, reason=...)` and keep the old values.
Only `RUNTIME` parameters change while the node is active; the others take effect at the next
configure / activate.

The input QoS (`image_qos`): `qos_reliability: auto` and `qos_depth: 0` (the defaults) follow the
mode. Lossless is lossless end to end: reliable, with a history as deep as the node's queue; an
explicit best_effort or a shallow depth with `lossless: true` is refused with the reason. Live
(auto) subscribes reliable when every publisher of the image topic offers reliable (a camera
driver with the default QoS), best effort otherwise (a driver with the sensor-data QoS); the node
re-checks that while active.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass
from typing import Any

from motpose_core.catalog import CatalogError, ObjectCatalog

RELIABILITIES = ("auto", "best_effort", "reliable")
LOSSLESS_MIN_DEPTH = 10  # lossless mode: the shallowest explicit qos_depth accepted
LIVE_AUTO_DEPTH = 5  # live mode, qos_depth 0: a few frames, so that none falls out of DDS's history while
# the executor waits (the GIL); the node itself still keeps only the newest
POSE_SOURCES = ("regressed", "pnp")
PRECISIONS = ("auto", "fp32", "bf16")  # motpose_core.precision; fp16 is left to training on CUDA
RUNTIME = frozenset({"known_objects", "score_threshold", "duplicate_iou", "max_gap_s"})
_DEVICE = re.compile(r"^(cpu|cuda(:\d+)?)$")


class ParamError(ValueError):
    """An invalid parameter value; the message is the reason given back to the caller."""


@dataclass(frozen=True)
class NodeParams:
    """Every parameter of `motpose_node`, validated (see config/node.yaml for the meaning)."""

    checkpoint: str = ""
    catalog: str = ""
    device: str = "cpu"
    precision: str = "auto"
    score_threshold: float = 0.5
    duplicate_iou: float = 0.5  # motpose_core.model.postprocess.DUPLICATE_IOU (a test holds them equal;
    # this module loads without torch)
    window: int = 0
    temporal_fusion: bool = True
    pose_source: str = "regressed"
    max_gap_s: float = 0.5
    qos_reliability: str = "auto"
    qos_depth: int = 0
    lossless: bool = False
    queue_limit: int = 100
    compressed: bool = False
    autostart: bool = True
    publish_tf: bool = False
    known_objects: tuple[str, ...] = ()


DESCRIPTIONS: dict[str, str] = {
    "checkpoint": "path of the MOTPose checkpoint (.pt) loaded on configure ('' = the shipped model)",
    "catalog": "object catalogue YAML ('' = config/objects/ycbv.yaml)",
    "device": "cpu, cuda or cuda:N (CUDA unavailable: a warning and the CPU)",
    "precision": "inference precision: auto (the checkpoint's `motpose export --precision` if it "
                 "records one, else bf16 where the hardware computes it natively, else fp32), fp32 or bf16",
    "score_threshold": "minimum detection score in [0, 1] (runtime-changeable)",
    "duplicate_iou": "same-class detections whose boxes overlap with a larger IoU are one object, the "
                     "highest-scoring one is published; in (0, 1], 1 = no suppression (runtime-changeable)",
    "window": "temporal window T in frames; 0 = the model's trained window, never more than it",
    "temporal_fusion": "fuse the last T frames (false: single-frame inference)",
    "pose_source": "regressed (pose head) or pnp (PnP on the predicted keypoints)",
    "max_gap_s": "reset the temporal buffer when consecutive stamps are further apart (runtime-changeable)",
    "qos_reliability": "image / camera_info subscription reliability: auto (lossless: reliable; live: "
                       "reliable when every publisher is, else best effort), best_effort or reliable",
    "qos_depth": "image / camera_info subscription history depth, keep last N (0 = auto: 5 live, "
                 "queue_limit lossless)",
    "lossless": "queue and process every frame in order (bag replay) instead of dropping while busy",
    "queue_limit": "lossless mode: most frames waiting for the model; a frame arriving at a full queue "
                   "is dropped with a warning",
    "compressed": "subscribe to image/compressed (sensor_msgs/CompressedImage) instead of image",
    "autostart": "configure and activate at start (without a lifecycle manager)",
    "publish_tf": "publish each detection on /tf as the transform <class>_<id> under the image's frame",
    "known_objects": "informed detection: object names or ids, repeated per instance "
                     "([] = all objects; runtime-changeable)",
}


def _fields() -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(NodeParams)}


def _known_objects_value(value: Any) -> tuple[str, ...]:
    """A known_objects parameter value (string array, integer array or empty) as strings. A plain
    string is refused: the parameter would change type (a later list update would then fail)."""
    if value is None:
        return ()
    if isinstance(value, str):
        raise ParamError(f"known_objects must be a list of object names or ids, got the string {value!r}; "
                         f"write a list, e.g. known_objects:=\"['{value.split(',')[0].strip() or 'name'}']\"")
    if isinstance(value, list | tuple) or hasattr(value, "tolist"):
        items = list(value.tolist() if hasattr(value, "tolist") else value)
        if not items:
            return ()
        if all(isinstance(v, str) for v in items):
            if any(not v.strip() for v in items):
                raise ParamError("known_objects: empty name in the list")
            return tuple(v.strip() for v in items)
        if all(isinstance(v, int) and not isinstance(v, bool) for v in items):
            return tuple(str(v) for v in items)
    raise ParamError(f"known_objects must be a list of object names or ids, got {value!r}")


def validate(name: str, value: Any) -> Any:
    """The normalised value of parameter `name`, or ParamError naming the parameter and the problem."""
    fields = _fields()
    if name not in fields:
        raise ParamError(f"unknown parameter '{name}'")
    if name == "known_objects":
        return _known_objects_value(value)
    if name in ("score_threshold", "duplicate_iou", "max_gap_s"):
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ParamError(f"{name} must be a finite number, got {value!r}")
        value = float(value)
        if name == "score_threshold" and not 0.0 <= value <= 1.0:
            raise ParamError(f"score_threshold must be in [0, 1], got {value}")
        if name == "duplicate_iou" and not 0.0 < value <= 1.0:
            raise ParamError(f"duplicate_iou must be in (0, 1] (1 = no suppression), got {value}")
        if name == "max_gap_s" and not value > 0.0:
            raise ParamError(f"max_gap_s must be positive, got {value}")
        return value
    if name in ("window", "qos_depth", "queue_limit"):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParamError(f"{name} must be an integer, got {value!r}")
        if name == "window" and value < 0:
            raise ParamError(f"window must be >= 0 (0 = the model's trained window), got {value}")
        if name == "qos_depth" and not 0 <= value <= 10000:
            raise ParamError(f"qos_depth must be in 0..10000 (0 = auto), got {value}")
        if name == "queue_limit" and not 1 <= value <= 10000:
            raise ParamError(f"queue_limit must be in 1..10000, got {value}")
        return int(value)
    if fields[name].type in ("bool", bool):
        if not isinstance(value, bool):
            raise ParamError(f"{name} must be true or false, got {value!r}")
        return value
    if not isinstance(value, str):
        raise ParamError(f"{name} must be a string, got {value!r}")
    if name == "device" and not _DEVICE.match(value):
        raise ParamError(f"device must be cpu, cuda or cuda:N, got {value!r}")
    if name == "precision" and value not in PRECISIONS:
        raise ParamError(f"precision must be one of {', '.join(PRECISIONS)}, got {value!r}")
    if name == "pose_source" and value not in POSE_SOURCES:
        raise ParamError(f"pose_source must be one of {', '.join(POSE_SOURCES)}, got {value!r}")
    if name == "qos_reliability" and value not in RELIABILITIES:
        raise ParamError(f"qos_reliability must be one of {', '.join(RELIABILITIES)}, got {value!r}")
    return value


def resolve_known_objects(names: tuple[str, ...], catalog: ObjectCatalog) -> list[int] | None:
    """Object ids (repetition kept) for known_objects, None when empty; ParamError for unknown names."""
    if not names:
        return None
    ids = []
    for name in names:
        try:
            ids.append(catalog.resolve(name))
        except CatalogError as exc:
            raise ParamError(f"known_objects: {exc}") from exc
    return ids


def declare_parameters(node) -> NodeParams:
    """Declare every parameter on `node` and return them validated (ParamError on a bad value)."""
    from rcl_interfaces.msg import ParameterDescriptor

    defaults = NodeParams()
    values = {}
    for name in _fields():
        if name == "known_objects":
            # dynamically typed so that names, ids and an empty list ([] or '') are all accepted
            descriptor = ParameterDescriptor(description=DESCRIPTIONS[name], dynamic_typing=True)
            param = node.declare_parameter(name, None, descriptor)
        else:
            descriptor = ParameterDescriptor(description=DESCRIPTIONS[name])
            param = node.declare_parameter(name, getattr(defaults, name), descriptor)
        values[name] = validate(name, param.value)
    return check_consistency(NodeParams(**values))


def check_consistency(params: NodeParams) -> NodeParams:
    """`params` when its values agree with each other, else ParamError with the reason: lossless
    with a QoS that lets DDS drop frames is a contradiction, not a warning."""
    if params.lossless and params.qos_reliability == "best_effort":
        raise ParamError("lossless: true contradicts qos_reliability: best_effort (DDS drops best-effort "
                         "frames); use qos_reliability: auto or reliable")
    if params.lossless and 0 < params.qos_depth < LOSSLESS_MIN_DEPTH:
        raise ParamError(f"lossless: true needs qos_depth 0 (auto: queue_limit) or >= {LOSSLESS_MIN_DEPTH}, "
                         f"got {params.qos_depth} (a shallow history drops frames while the node is busy)")
    return params


def apply_updates(params: NodeParams, changes: dict[str, Any], active: bool) -> NodeParams:
    """`params` with `changes` (name -> new value) applied and validated; ParamError with the reason."""
    values = {}
    for name, value in changes.items():
        if name not in _fields():
            continue  # not ours (e.g. use_sim_time)
        if active and name not in RUNTIME:
            raise ParamError(f"{name} cannot change while the node is active (deactivate first; "
                             f"changeable while active: {', '.join(sorted(RUNTIME))})")
        values[name] = validate(name, value)
    return check_consistency(dataclasses.replace(params, **values))


def input_depth(params: NodeParams) -> int:
    """The input history depth: qos_depth, or for 0 (auto) LIVE_AUTO_DEPTH live and queue_limit lossless."""
    if params.qos_depth:
        return params.qos_depth
    return params.queue_limit if params.lossless else LIVE_AUTO_DEPTH


def input_reliable(params: NodeParams, publishers_reliable: bool | None = None) -> bool:
    """Whether the input subscriptions are reliable. `publishers_reliable` (live auto only): True when
    every publisher of the image topic offers reliable, False when one does not, None when none is
    known yet (then best effort, which matches every publisher)."""
    if params.qos_reliability != "auto":
        return params.qos_reliability == "reliable"
    return params.lossless or bool(publishers_reliable)


def image_qos(params: NodeParams, publishers_reliable: bool | None = None):
    """The QoS of the image and camera_info subscriptions (module docstring)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    reliable = input_reliable(params, publishers_reliable)
    reliability = ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=input_depth(params), reliability=reliability,
                      durability=DurabilityPolicy.VOLATILE)
