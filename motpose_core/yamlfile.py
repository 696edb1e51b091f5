"""Reading YAML files (configs, object catalogues) safely, with errors that name the file.

`SafeLoader` is PyYAML's safe loader with YAML 1.2's float rule: `1e-4` (no dot) is a number, as
a user writing `lr: 1e-4` means, where YAML 1.1 reads a string. `read_config_yaml` adds config
inheritance: a top-level `base: other.yaml` starts the file from another one.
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


BASE_KEY = "base"


def read_config_yaml(path: str | Path, error: type[Exception] = ValueError) -> Any:
    """`read_yaml` of a config that may start from another: a top-level `base: other.yaml` (relative to
    the file; it may have a base of its own) is read first, then this file's values override it, mappings
    key by key (`merge_mappings`). The result holds no `base` key."""
    return _read_layered(Path(path), error, ())


def _read_layered(path: Path, error: type[Exception], chain: tuple[Path, ...]) -> Any:
    if path.resolve() in chain:
        raise error(f"{path}: {BASE_KEY}: the chain of base files comes back to this file")
    data = read_yaml(path, error)
    if not isinstance(data, dict) or BASE_KEY not in data:
        return data
    over = dict(data)
    base = over.pop(BASE_KEY)
    if not isinstance(base, str) or not base:
        raise error(f"{path}: {BASE_KEY}: must be the path of a YAML file, got {base!r}")
    try:
        under = _read_layered(path.parent / base, error, (*chain, path.resolve()))
    except error as exc:
        raise error(f"{path}: {BASE_KEY}: {exc}") from exc
    if not isinstance(under, dict):
        raise error(f"{path}: {BASE_KEY}: {base} does not hold a mapping at the top level")
    return merge_mappings(under, over)


def merge_mappings(base: dict, override: dict) -> dict:
    """`base` updated by `override`: where both hold a mapping under a key they merge recursively; any
    other value of `override` (a list too) replaces the base's. Neither input is modified."""
    out = dict(base)
    for key, value in override.items():
        both = isinstance(value, dict) and isinstance(out.get(key), dict)
        out[key] = merge_mappings(out[key], value) if both else value
    return out
