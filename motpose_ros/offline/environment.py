"""Process environment overrides for the DDS participants this process creates (replay through the
node, the node benchmark): set or remove variables, keep the previous values, put them back; and
the environment of a node subprocess started beside them (`node_process_env`)."""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

# Discovery limited to this machine (Jazzy's variable; the older ROS_LOCALHOST_ONLY would conflict,
# static peers would add other hosts).
LOCAL_DISCOVERY: dict[str, str | None] = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
                                          "ROS_LOCALHOST_ONLY": None, "ROS_STATIC_PEERS": None}


def set_environ(values: Mapping[str, str | None]) -> dict[str, str | None]:
    """Set each variable (a string) or remove it (None); returns the previous values, which
    `set_environ` takes back to restore them."""
    previous = {key: os.environ.get(key) for key in values}
    for key, value in values.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value
    return previous


@contextmanager
def scoped_environ(values: Mapping[str, str | None]) -> Iterator[None]:
    """`set_environ(values)` for the duration of a with block."""
    previous = set_environ(values)
    try:
        yield
    finally:
        set_environ(previous)


def node_process_env(**overrides: str) -> dict[str, str]:
    """This process's environment (with its DDS settings) for a `python -m motpose_ros.runtime.node` child:
    unbuffered output, this checkout first on PYTHONPATH, and `overrides`."""
    env = dict(os.environ, PYTHONUNBUFFERED="1", **overrides)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH", "")) if p)
    return env
