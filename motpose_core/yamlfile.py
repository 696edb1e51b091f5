"""Reading YAML files (configs, object catalogues) safely, with errors that name the file.

`SafeLoader` is PyYAML's safe loader with YAML 1.2's float rule: `1e-4` (no dot) is a number, as
a user writing `lr: 1e-4` means, where YAML 1.1 reads a string.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import yaml


class SafeLoader(yaml.SafeLoader):
    """yaml.SafeLoader that also reads exponent numbers without a dot (`1e-4`, `5E+3`) as floats."""


SafeLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float", re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"))


def load_yaml(text: str) -> Any:
    """Parse YAML text safely (no Python objects), with `SafeLoader`'s float rule."""
    return yaml.load(text, Loader=SafeLoader)


def read_yaml(path: str | Path, error: type[Exception] = ValueError) -> Any:
    """`load_yaml` of the file at `path`; a missing, unreadable or malformed file raises
    `error` with a message that starts with the path."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: file not found")
    try:
        return load_yaml(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{path}: cannot read the file ({exc})") from exc
    except yaml.YAMLError as exc:
        raise error(f"{path}: not valid YAML ({exc})") from exc
