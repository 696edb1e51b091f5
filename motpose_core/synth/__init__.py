"""SynPick-style synthetic bin-picking data: pybullet physics, its CPU renderer, BOP files on disk.

`generate(cfg, out, splits, sequences, workers)` writes whole splits; `generate_sequence` one sequence.
"""

from motpose_core.synth.config import SPLITS, GeneratorConfig, GeneratorConfigError
from motpose_core.synth.generate import SequenceResult, generate, generate_sequence, sequence_seed

__all__ = ["SPLITS", "GeneratorConfig", "GeneratorConfigError", "SequenceResult", "generate",
           "generate_sequence", "sequence_seed"]
