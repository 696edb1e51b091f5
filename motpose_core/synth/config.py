"""Generator settings: the SynPick split names, their gripper actions and the validated options.

The defaults follow SynPick: 15 fps, 1/240 s physics steps (16 per frame), a camera about 2 m above
the tote with a 20 degree horizontal field of view, objects drawn until they fill ~7 litres, and
240 training / 60 test simulations per action.
"""

from __future__ import annotations

from dataclasses import dataclass

# SynPick split folder -> gripper action.
SPLITS: dict[str, str] = {
    "train_pick3": "pick_targeted",
    "train_move3": "move",
    "train_pick_bad": "pick_untargeted",
    "test_pick3": "pick_targeted",
    "test_move3": "move",
    "test_pick_bad": "pick_untargeted",
}
ACTIONS = ("move", "pick_targeted", "pick_untargeted")
GRIPPER_OBJ_ID = 22
FPS = 15
PHYSICS_HZ = 240
STEPS_PER_FRAME = PHYSICS_HZ // FPS  # 16
DEPTH_SCALE = 0.1  # depth_mm = png value * DEPTH_SCALE, as SynPick
LITE_RESOLUTION = (320, 240)
DEFAULT_RESOLUTION = (640, 480)
# How proxies look (objects without a BOP mesh): "faces" (default) every face its own glyph over the
# class texture (`synth.face_look`); "tinted" the same with each face's texture tinted its own colour;
# "marked" one corner mark per face (`textures.proxy_atlas`, the data of the d8 pair and earlier marked
# pairs); "plain" pybullet's primitives with the class texture on every face (the v4 pair and earlier).
LOOKS = ("faces", "tinted", "marked", "plain")


class GeneratorConfigError(ValueError):
    """An invalid generator option; the message names the option."""


def synpick_sequence_count(split: str) -> int:
    """SynPick's simulations per split: 240 for training splits, 60 for test splits."""
    return 240 if split.startswith("train") else 60


@dataclass(frozen=True)
class GeneratorConfig:
    """Options of one generation run (shared by every sequence; seeds differ per sequence)."""

    resolution: tuple[int, int] = DEFAULT_RESOLUTION  # (width, height) pixels
    frames: int = 150  # frames per sequence (10 s at 15 fps: about three picks)
    objects: int | None = None  # objects per scene; None: draw until ~7 litres as SynPick
    fill_litres: float = 7.0  # volume drawn when `objects` is None
    seed: int = 0
    camera_height_m: float = 2.0  # camera distance above the tote floor centre
    fov_deg: float = 20.0  # horizontal field of view
    camera_tilt_deg: float = 0.0  # viewing angle from vertical, around the tote's x axis
    jpeg_quality: int = 95
    models_dir: str | None = None  # a BOP models/ folder: real meshes and sizes
    look: str = "faces"  # proxy look, one of LOOKS

    def __post_init__(self) -> None:
        w, h = self.resolution
        if not (16 <= w <= 8192 and 16 <= h <= 8192):
            raise GeneratorConfigError(f"resolution: width and height must be in 16..8192, got {w}x{h}")
        if self.frames < 1:
            raise GeneratorConfigError(f"frames: must be >= 1, got {self.frames}")
        if self.objects is not None and not 1 <= self.objects <= 40:
            raise GeneratorConfigError(f"objects: must be in 1..40, got {self.objects}")
        if self.fill_litres <= 0:
            raise GeneratorConfigError(f"fill_litres: must be positive, got {self.fill_litres}")
        if not 0.8 <= self.camera_height_m <= 5.0:
            raise GeneratorConfigError(f"camera_height_m: must be in 0.8..5.0 m, got {self.camera_height_m}")
        if not 5.0 <= self.fov_deg <= 120.0:
            raise GeneratorConfigError(f"fov_deg: must be in 5..120 degrees, got {self.fov_deg}")
        if not 0.0 <= self.camera_tilt_deg <= 45.0:
            raise GeneratorConfigError(f"camera_tilt_deg: must be in 0..45, got {self.camera_tilt_deg}")
        if self.look not in LOOKS:
            raise GeneratorConfigError(f"look: must be one of {', '.join(LOOKS)}, got {self.look!r}")
        if not 1 <= self.jpeg_quality <= 100:
            raise GeneratorConfigError(f"jpeg_quality: must be in 1..100, got {self.jpeg_quality}")


def parse_resolution(text: str) -> tuple[int, int]:
    """'640x480' -> (640, 480)."""
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise GeneratorConfigError(f"resolution: expected WIDTHxHEIGHT such as 640x480, got {text!r}")
    return int(parts[0]), int(parts[1])
