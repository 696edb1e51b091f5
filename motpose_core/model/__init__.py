"""The MOTPose model package (DETR layout: one concept per file).

Public entry points: `ModelConfig`, `MOTPose`, `StreamingPredictor`, `Detection`, `postprocess`,
`apply_known_objects`; checkpoints live in `motpose_core.checkpoint`.
"""

from motpose_core.model.config import ModelConfig
from motpose_core.model.motpose import MOTPose
from motpose_core.model.postprocess import Detection, apply_known_objects, postprocess
from motpose_core.model.streaming import StreamingPredictor

__all__ = ["Detection", "MOTPose", "ModelConfig", "StreamingPredictor", "apply_known_objects", "postprocess"]
