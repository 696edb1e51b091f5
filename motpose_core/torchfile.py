"""Reading torch files (checkpoints, weights, resume states) safely, with errors that name the file.

`weights_only=True` always: the files hold tensors, plain containers and strings (configs as JSON),
never pickled objects, so a file from elsewhere cannot run code when it is loaded.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch


def read_torch_file(path: str | Path, what: str, error: type[Exception] = ValueError,
                    missing: type[Exception] | None = None) -> Any:
    """The contents of the torch file at `path`, loaded to the CPU. A missing file raises `missing`
    (default `error`) saying "`what` not found: path", an unreadable one `error` starting with the
    path."""
    path = Path(path)
    if not path.is_file():
        raise (missing or error)(f"{what} not found: {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise error(f"{path}: not a readable {what} ({type(exc).__name__}: {exc})") from exc
