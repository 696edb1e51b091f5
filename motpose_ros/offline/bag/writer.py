"""Atomic output files: a rosbag2 (MCAP, zstd-compressed chunks) bag and small text files.

A result is written completely or not at all. The bag is built inside a hidden temporary folder
next to its destination and moved into place by one rename when it is closed; on any error the
temporary folder is removed and an existing file at the destination is left untouched.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import uuid
from pathlib import Path
from types import TracebackType

from rosbags.interfaces import Connection
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

from motpose_ros.offline.bag.typestore import typestore


class OutputExistsError(FileExistsError):
    """The destination exists and overwriting was not asked for."""


def check_destination(path: Path, overwrite: bool) -> None:
    """Raise `OutputExistsError` when `path` exists and `overwrite` is false; create its parent."""
    if path.exists() and not overwrite:
        raise OutputExistsError(f"{path}: exists already (pass --overwrite to replace it)")
    path.parent.mkdir(parents=True, exist_ok=True)


def _replace(tmp: Path, final: Path) -> None:
    """Move `tmp` onto `final`, replacing a file or a bag folder that is there."""
    if final.is_dir() and not final.is_symlink():
        old = final.with_name(f".{final.name}.old-{os.getpid()}")
        final.rename(old)
        tmp.rename(final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)


class AtomicBagWriter:
    """Write a rosbag2 MCAP bag at `path` atomically; use as a context manager.

    `add_topic` registers a topic (message definition from our typestore, or given explicitly to
    copy a connection of another bag); `write` stores already serialised CDR bytes.
    """

    def __init__(self, path: str | Path, overwrite: bool = False, custom_data: dict[str, str] | None = None):
        self.path = Path(path)
        self.overwrite = overwrite
        self.custom_data = dict(custom_data or {})
        self._tmpdir: Path | None = None
        self._writer: Writer | None = None
        self._connections: dict[str, Connection] = {}
        self.counts: dict[str, int] = {}

    def __enter__(self) -> AtomicBagWriter:
        check_destination(self.path, self.overwrite)
        self._tmpdir = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.partial-", dir=self.path.parent))
        writer = Writer(self._tmpdir / self.path.name, version=9, storage_plugin=StoragePlugin.MCAP)
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        for key, value in self.custom_data.items():
            writer.set_custom_data(key, value)
        writer.open()
        self._writer = writer
        return self

    def add_topic(
        self, topic: str, msgtype: str, msgdef: str | None = None, digest: str | None = None
    ) -> None:
        """Register `topic` once; later calls with the same topic are ignored."""
        assert self._writer is not None, "add_topic outside the context"
        if topic in self._connections:
            return
        if not msgdef or not digest:  # a bare .mcap file carries no RIHS01 digest
            conn = self._writer.add_connection(topic, msgtype, typestore=typestore())
        else:
            conn = self._writer.add_connection(topic, msgtype, msgdef=msgdef, rihs01=digest)
        self._connections[topic] = conn
        self.counts[topic] = 0

    def write(self, topic: str, timestamp_ns: int, data: bytes | memoryview) -> None:
        """Store one serialised message of a registered topic at log time `timestamp_ns`."""
        assert self._writer is not None, "write outside the context"
        self._writer.write(self._connections[topic], int(timestamp_ns), data)
        self.counts[topic] += 1

    def write_msg(self, topic: str, msgtype: str, timestamp_ns: int, msg: object) -> None:
        """Serialise a rosbags message with our typestore and store it (registering the topic)."""
        self.add_topic(topic, msgtype)
        self.write(topic, timestamp_ns, typestore().serialize_cdr(msg, msgtype))

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        writer, tmpdir = self._writer, self._tmpdir
        self._writer = None
        try:
            if exc_type is None and writer is not None and tmpdir is not None:
                writer.close()
                _replace(tmpdir / self.path.name, self.path)
            elif writer is not None:
                writer.abort()
        finally:
            if tmpdir is not None:
                shutil.rmtree(tmpdir, ignore_errors=True)


def temp_sibling(path: str | Path) -> Path:
    """A fresh hidden temporary path in the same folder as `path` (so a rename onto it is atomic)."""
    path = Path(path)
    return path.with_name(f".{path.name}.partial-{os.getpid()}-{uuid.uuid4().hex[:8]}")
