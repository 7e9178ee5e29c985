"""Writing an output file or folder whole: named checks first, then write-and-rename, with the
permissions any other new file of the user's gets.

A temporary file or folder (`tempfile`) is private (0600 / 0700); an output renamed from one
would stay private, so a controller's transfer service running as another user could not read
it. Here it gets 0666 / 0777 less the process' umask, as `open` and `mkdir` would give. A path
that names a folder, a device or a FIFO is never replaced: renaming over /dev/full as root
replaces the device itself.
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from functools import lru_cache
from pathlib import Path
from typing import IO, Callable

from sloshplan.errors import SceneError

PROC_STATUS = "/proc/self/status"


@lru_cache(maxsize=1)
def umask() -> int:
    """This process' umask (read from /proc where it says, else set and put back once)."""
    try:
        with open(PROC_STATUS, encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def public_mode(folder: bool = False) -> int:
    """The mode `open` (0666) or `mkdir` (0777) gives a new file or folder under the umask."""
    return (0o777 if folder else 0o666) & ~umask()


def check_output_file(path: Path, key: str) -> None:
    """Raise SceneError naming `key` unless `path` may be written as a file: absent or a
    regular file, in a folder (or where one can be made)."""
    path = Path(path)
    try:
        mode = os.stat(path).st_mode
    except (FileNotFoundError, NotADirectoryError):
        mode = None
    except OSError as exc:
        raise SceneError(f"{key}: {path}: {exc.strerror or exc}", key=key, file=str(path)) from None
    if mode is not None and not stat.S_ISREG(mode):
        kind = "a folder" if stat.S_ISDIR(mode) else "not a regular file (a device, a FIFO or a socket)"
        raise SceneError(f"{key}: {path} is {kind}; name a file to write", key=key, file=str(path))
    check_output_folder(path.parent, key)


def check_output_folder(path: Path, key: str) -> None:
    """Raise SceneError naming `key` unless `path` is a folder or one can be made there (checked
    before a long command starts, not when it writes its results)."""
    path = Path(path)
    for folder in (path, *path.parents):
        if folder.exists():
            if not folder.is_dir():
                where = "is not a folder" if folder == path else f"cannot be made: {folder} is not a folder"
                raise SceneError(f"{key}: {path} {where}", key=key, file=str(path))
            return


def write_file_atomic(path: Path, key: str, write: Callable[[IO[str]], None], newline: str | None = None) -> None:
    """Write the text file `path` whole: `write(fh)` into a temporary file beside it, then rename
    it into place with the usual permissions (`public_mode`). Nothing is left behind on failure;
    `path` is checked (`check_output_file`, naming `key`) before anything is written."""
    path = Path(path)
    check_output_file(path, key)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline=newline) as fh:
            os.fchmod(fh.fileno(), public_mode())
            write(fh)
        check_output_file(path, key)  # again: something may have been put there meanwhile
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def make_public(folder: Path) -> None:
    """Give a folder made by `tempfile.mkdtemp` the mode `mkdir` would have given it."""
    os.chmod(folder, public_mode(folder=True))


__all__ = ["umask", "public_mode", "check_output_file", "check_output_folder", "write_file_atomic", "make_public"]
