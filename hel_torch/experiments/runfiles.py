"""The files that mark a run's progress, written so that none is ever half-written and read so that a damaged
one is never taken for a valid one.

A run directory holds ``config.yaml`` (the resolved config: the directory is a run), ``map.sha256`` (the content of
the map it explores), ``platform.json`` (what its numbers depend on besides config and code: the library versions
and the CPU kernels torch dispatches to, :func:`hel_torch.experiments.train.run_platform`), ``checkpoint.pt``
(where a killed run resumes) and ``final_metrics.json`` (the run is done); a sweep directory holds ``sweep.yaml``.
Each is written by :func:`atomic_write`: to ``<name>.tmp``, fsynced, then renamed over the old file, so that a
kill, a full disk or a read-only directory leaves the old file or the new one, never a part of one, and no ``.tmp``
behind. A checkpoint carries the sha256 of its payload in its first line (:func:`write_checked`), so a truncated or
corrupted one is refused instead of resuming a run from wrong numbers. This module imports neither torch nor the
environments: the analysis reads these files too.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from pathlib import Path

CONFIG = "config.yaml"
CHECKPOINT = "checkpoint.pt"
FINAL_METRICS = "final_metrics.json"
MAP_DIGEST = "map.sha256"
PLATFORM = "platform.json"

_CHECKED_HEADER = b"hel_torch checksum sha256="
_DIGEST_LENGTH = 64


class RunFileError(Exception):
    """A run's file cannot be written, or cannot be trusted when read; the message is one line naming it."""


def atomic_write(path: str | Path, *chunks: bytes | memoryview) -> None:
    """Write ``chunks`` as the whole content of ``path``, all or nothing.

    Raises RunFileError naming the path and the cause (no space left, read-only, permission denied) when the
    write fails; the ``.tmp`` file is removed then, and ``path`` keeps its old content.
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as file:
            for chunk in chunks:
                file.write(chunk)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    except OSError as err:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        raise RunFileError(f"cannot write {path}: {err.strerror or err}") from None
    # The rename itself is durable only once the directory is synced (best effort: not every file system can).
    with contextlib.suppress(OSError):
        directory = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(directory)
        finally:
            os.close(directory)


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write(path, text.encode("utf-8"))


def write_checked(path: str | Path, payload: bytes | memoryview) -> None:
    """:func:`atomic_write` of ``payload`` behind a first line holding its sha256 (see :func:`read_checked`)."""
    digest = hashlib.sha256(payload).hexdigest().encode("ascii")
    atomic_write(path, _CHECKED_HEADER + digest + b"\n", payload)


def read_checked(path: str | Path) -> memoryview:
    """The payload of a file written by :func:`write_checked`, after checking its sha256.

    Raises RunFileError in one line naming the file when it is empty, truncated, corrupted or not such a file.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise RunFileError(f"{path}: cannot read: {err.strerror or err}") from None
    if not data:
        raise RunFileError(f"{path}: empty file (0 bytes); remove it to start the run again from its beginning")
    header_end = len(_CHECKED_HEADER) + _DIGEST_LENGTH
    if not data.startswith(_CHECKED_HEADER) or data[header_end : header_end + 1] != b"\n":
        raise RunFileError(f"{path}: not a hel_torch checkpoint (no checksum line); remove it to start the run again")
    payload = memoryview(data)[header_end + 1 :]
    if hashlib.sha256(payload).hexdigest().encode("ascii") != data[len(_CHECKED_HEADER) : header_end]:
        raise RunFileError(
            f"{path}: damaged (its content does not match its sha256: truncated or corrupted); "
            "remove it to start the run again from its beginning"
        )
    return payload


def read_final_metrics(run_dir: str | Path) -> dict | None:
    """The run's final metrics, or None while it is not finished.

    A ``final_metrics.json`` that is not a JSON object (left empty by a crash of an older version, or edited) does
    not count as finished: resuming the run rewrites it from the run's last checkpoint, with the same numbers.
    """
    try:
        metrics = json.loads(Path(run_dir, FINAL_METRICS).read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return metrics if isinstance(metrics, dict) else None


def file_digest(path: str | Path) -> str:
    """The sha256 of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def read_map_digest(run_dir: str | Path) -> str | None:
    """The sha256 of the map a run explored, as recorded when it started; None for runs from before it was."""
    try:
        digest = Path(run_dir, MAP_DIGEST).read_text().strip()
    except (OSError, UnicodeDecodeError):
        return None
    return digest or None


def read_platform(run_dir: str | Path) -> dict | None:
    """The platform a run started on (``platform.json``); None for runs from before it was recorded, or a damaged
    file."""
    try:
        platform = json.loads(Path(run_dir, PLATFORM).read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return platform if isinstance(platform, dict) else None
