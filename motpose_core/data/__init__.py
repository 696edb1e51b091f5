"""Dataset access: SynPick / BOP sequences on disk (`reader`) and training windows (`dataset`).

`motpose_core.data.dataset` imports torch; it is not imported here so that the reader stays light.
"""

from motpose_core.data.reader import (
    DataError,
    find_sequences,
    frame_K,
    load_depth,
    load_image,
    load_mask,
    read_sequence,
    read_split,
)
from motpose_core.data.types import Frame, ObjectAnnotation, Sequence

__all__ = ["DataError", "Frame", "ObjectAnnotation", "Sequence", "find_sequences", "frame_K", "load_depth",
           "load_image", "load_mask", "read_sequence", "read_split"]
