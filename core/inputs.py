"""Reading an input file (scene, tray-motion CSV, URDF) without trusting its size.

Every input file is read through `read_input`: it must be a regular file, and at most its kind's
limit is ever read into memory (a file that goes on past it, `/dev/zero` or a log of hours, is
refused after the limit's worth of bytes, never read whole). A FIFO or a device is refused
before it is opened, so a file that never ends cannot hang a run.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from sloshplan.errors import InputFileError

SCENE_FILE_MAX_BYTES = 1 << 20
"""The largest scene file read (1 MiB). The longest valid lists (1000 points, 1000 volumes, 200
containers) written with full double precision take about 0.25 MB; PyYAML parses about 1 MB/s."""
MOTION_FILE_MAX_BYTES = 64 << 20
"""The largest tray-motion CSV read (64 MiB): about 1.2 million rows, 4 kHz for 5 minutes. The
sloshing check of that long a motion already needs more than the default memory budget."""
URDF_FILE_MAX_BYTES = 16 << 20
"""The largest URDF read (16 MiB). The URDFs of example-robot-data are at most a few hundred kB
(meshes are separate files, never read)."""


def read_input(path: str | Path, *, max_bytes: int, what: str, key: str | None = None) -> bytes:
    """The bytes of the regular file at `path`, at most `max_bytes` of them. InputFileError (one
    line naming the file, and `key` when a scene key named it) when it is missing, not a regular
    file, unreadable or larger than `max_bytes`."""
    p = Path(path)
    where = f"{key}: " if key else ""
    try:
        info = os.stat(p)
    except FileNotFoundError:
        raise InputFileError(f"{where}{p}: no such {what}", key=key, file=str(p)) from None
    except OSError as exc:
        raise InputFileError(f"{where}{p}: cannot read the {what} ({exc.strerror or exc})", key=key,
                             file=str(p)) from None
    if stat.S_ISDIR(info.st_mode):
        raise InputFileError(f"{where}{p}: is a folder, not a {what}", key=key, file=str(p))
    if not stat.S_ISREG(info.st_mode):
        raise InputFileError(f"{where}{p}: not a regular file (a {what} is read from a file, not a pipe "
                             "or a device)", key=key, file=str(p))
    try:
        with open(p, "rb") as fh:
            data = fh.read(max_bytes + 1)
    except OSError as exc:
        raise InputFileError(f"{where}{p}: cannot read the {what} ({exc.strerror or exc})", key=key,
                             file=str(p)) from None
    if len(data) > max_bytes:
        raise InputFileError(f"{where}{p}: larger than {_size(max_bytes)}, the most a {what} may be", key=key,
                             file=str(p))
    return data


def decode_text(data: bytes, path: str | Path, *, what: str, key: str | None = None) -> str:
    """UTF-8 text of an input file's bytes (a leading byte-order mark dropped); InputFileError
    naming the file and the first bad byte's offset otherwise."""
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        where = f"{key}: " if key else ""
        raise InputFileError(f"{where}{path}: the {what} is not UTF-8 text (byte {exc.start})", key=key,
                             file=str(path)) from None


def _size(n: int) -> str:
    return f"{n / (1 << 20):g} MiB" if n >= 1 << 20 else f"{n} bytes"


__all__ = ["read_input", "decode_text", "SCENE_FILE_MAX_BYTES", "MOTION_FILE_MAX_BYTES", "URDF_FILE_MAX_BYTES"]
