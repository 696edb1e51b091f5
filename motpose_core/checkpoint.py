"""Model checkpoints: a state dict plus the model config and extra information as JSON strings.

File layout (torch.save of a plain dict, loadable with `torch.load(..., weights_only=True)`):
    {"format": "motpose-checkpoint", "version": 1, "state_dict": {name: tensor},
     "config": JSON of ModelConfig.to_dict(), "extra": JSON of the caller's dict, "half": bool}
With `half=True` floating-point tensors are stored as float16 (half the size) and loaded back
as float32. `extra["precision"]`, where present, is the compute precision `motpose export` recorded
(one of `motpose_core.precision.PRECISIONS`; absent = auto, as in training checkpoints and exports
made before it); any other value is a damaged checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import torch

from motpose_core.model.config import ModelConfig
from motpose_core.model.motpose import MOTPose
from motpose_core.precision import PRECISIONS
from motpose_core.torchfile import read_torch_file

FORMAT = "motpose-checkpoint"
VERSION = 1
# The model that ships with the repository (the lite configuration with temporal fusion).
SHIPPED_CHECKPOINT = Path(__file__).resolve().parent.parent / "models" / "motpose_lite.pt"


class CheckpointError(ValueError):
    """A checkpoint file is missing, unreadable, or does not match its config; names the file."""


def save_checkpoint(path: str | Path, model: MOTPose, cfg: ModelConfig, extra: dict[str, Any] | None = None,
                    half: bool = False, training: dict[str, Any] | None = None) -> Path:
    """Write `model`'s weights with `cfg` and the JSON-serialisable `extra` to `path`.

    `training` (optimiser / scheduler / RNG state of a resumable run: tensors and plain types only,
    so `weights_only` loading still works) is stored under its own key when given.
    """
    path = Path(path)
    state = {}
    for name, tensor in model.state_dict().items():
        tensor = tensor.detach().cpu()
        state[name] = tensor.half() if half and tensor.is_floating_point() else tensor.clone()
    try:
        extra_json = json.dumps(extra or {})
    except TypeError as exc:
        raise CheckpointError(f"{path}: 'extra' must be JSON-serialisable ({exc})") from exc
    payload = {"format": FORMAT, "version": VERSION, "state_dict": state,
               "config": json.dumps(cfg.to_dict()), "extra": extra_json, "half": bool(half)}
    if training is not None:
        payload["training"] = training
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    return path


def read_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], ModelConfig, dict[str, Any]]:
    """The validated contents of a checkpoint file: (state_dict in float32, config, extra)."""
    state, cfg, extra, _ = read_checkpoint_payload(path)
    return state, cfg, extra


def read_checkpoint_payload(path: str | Path
                            ) -> tuple[dict[str, torch.Tensor], ModelConfig, dict[str, Any], dict[str, Any]]:
    """`read_checkpoint`'s (state_dict, config, extra) and the whole loaded file, in one read (the
    training state of a resumable run is its "training" entry)."""
    path = Path(path)
    payload = read_torch_file(path, "checkpoint", CheckpointError)
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a MOTPose checkpoint (no '{FORMAT}' marker)")
    if payload.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {payload.get('version')!r}, expected {VERSION}")
    try:
        cfg_dict = json.loads(payload["config"])
        extra = json.loads(payload["extra"])
        state = payload["state_dict"]
    except (KeyError, TypeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{path}: damaged checkpoint ({exc})") from exc
    if extra.get("precision", "auto") not in PRECISIONS:
        raise CheckpointError(f"{path}: recorded precision {extra['precision']!r} is not one of "
                              f"{', '.join(PRECISIONS)}")
    try:
        cfg = ModelConfig.from_dict(cfg_dict, source=f"{path} (config)")
    except (ValueError, TypeError) as exc:
        raise CheckpointError(str(exc)) from exc
    state = {k: v.float() if v.is_floating_point() else v for k, v in state.items()}
    return state, cfg, extra, payload


def load_checkpoint(path: str | Path,
                    device: str | torch.device = "cpu") -> tuple[MOTPose, ModelConfig, dict]:
    """Build the model of a checkpoint, load its weights, move it to `device`, set eval mode."""
    state, cfg, extra = read_checkpoint(path)
    # The weights come from the checkpoint: do not read the ImageNet file named in the config.
    model = MOTPose(dataclasses.replace(cfg, pretrained=None))
    model.cfg = cfg
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: weights do not match the stored model config ({exc})") from exc
    return model.to(device).eval(), cfg, extra
