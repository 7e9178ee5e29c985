"""The compile cache on disk (`jit.cache_directory()`): what it holds, and removing what has not
been loaded for a while.

Every new version of the OCP code, compiler flag set or CasADi version keys new libraries (a few
MB each), and the old ones are never loaded again: a line machine that upgrades sloshplan keeps
collecting them. A library's modification time is when it was last loaded (`jit.mark_used`), so
`sloshplan cache --prune-days D` can remove those unused for D days. A native build
(`native-<cpu id>/`) is only ever loaded next to its -O1 library; it goes with it.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from sloshplan import jit

logger = logging.getLogger(__name__)

DAY_S = 86400.0


@dataclass(frozen=True)
class CacheEntry:
    """One library of the cache with its side files (`LIBRARY_FILE`)."""

    name: str  # <tag>_<digest>
    folder: Path
    files: tuple[Path, ...]
    size_bytes: int
    last_used_s: float  # epoch s: the library's mtime (the newest file's when it is unfinished)
    native_cpu: str | None  # the CPU id of a native build; None for a -O1 library
    finished: bool  # False: a compile that failed, was cut short, or is still running

    def idle_days(self, now_s: float) -> float:
        return max(now_s - self.last_used_s, 0.0) / DAY_S


@dataclass(frozen=True)
class CacheInventory:
    """What a cache folder holds: its libraries, leftovers (unfinished build folders, temporary
    `.<name>.<pid>` files of writes a crash cut short) and what else takes room (rate log, slots)."""

    directory: Path
    entries: tuple[CacheEntry, ...]
    leftovers: tuple[Path, ...]
    other_bytes: int

    @property
    def total_bytes(self) -> int:
        return sum(e.size_bytes for e in self.entries) + self.other_bytes

    def stale(self, days: float, now_s: float) -> tuple[CacheEntry, ...]:
        """Entries not loaded for `days` or more, and the native builds of those -O1 libraries
        (or of ones that are gone): a native build is never loaded without its -O1 library."""
        old = {e.name for e in self.entries if e.native_cpu is None and e.idle_days(now_s) >= days}
        present = {e.name for e in self.entries if e.native_cpu is None and e.finished}
        return tuple(e for e in self.entries
                     if e.idle_days(now_s) >= days
                     or (e.native_cpu is not None and (e.name in old or e.name not in present)))


def _size(path: Path) -> int:
    try:
        if path.is_dir():
            return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
        return path.stat().st_size
    except OSError:
        return 0


LIBRARY_FILE = re.compile(r"^(?P<name>[A-Za-z0-9_]+_[0-9a-f]{20})\.")
"""A cache library's files: `<tag>_<20 hex digits>.so` and its side files `<same>.<anything>`
(bounds `.npz`, lock `.lock`, kept solver set-ups `.<hash>.nlpsol`)."""


def _entries(folder: Path, native_cpu: str | None) -> list[CacheEntry]:
    groups: dict[str, list[Path]] = {}
    for path in folder.iterdir():
        match = LIBRARY_FILE.match(path.name)
        if match and path.is_file():
            groups.setdefault(match["name"], []).append(path)
    out = []
    for name, files in sorted(groups.items()):
        library = folder / f"{name}.so"
        stamps = [p.stat().st_mtime for p in files]
        out.append(CacheEntry(name, folder, tuple(sorted(files)), sum(_size(p) for p in files),
                              library.stat().st_mtime if library in files else max(stamps), native_cpu,
                              library in files))
    return out


def inventory(directory: Path | None = None) -> CacheInventory:
    """The libraries and other files of the cache folder (`jit.cache_directory()` by default)."""
    root = Path(directory) if directory is not None else jit.cache_directory()
    if not root.is_dir():
        return CacheInventory(root, (), (), 0)
    entries = _entries(root, None)
    leftovers, other = [], 0
    for path in sorted(root.iterdir()):
        if path.is_dir() and path.name.startswith(jit.NATIVE_PREFIX):
            entries += _entries(path, path.name[len(jit.NATIVE_PREFIX):])
            hidden = [p for p in path.iterdir() if p.is_file() and p.name.startswith(".")]
            leftovers += hidden
            other += sum(_size(p) for p in hidden)
        elif (path.is_dir() and path.name.startswith("build-")) or (path.is_file() and path.name.startswith(".")):
            leftovers.append(path)
            other += _size(path)
        elif path.is_file() and not LIBRARY_FILE.match(path.name):
            other += _size(path)
    return CacheInventory(root, tuple(entries), tuple(leftovers), other)


@dataclass(frozen=True)
class Pruned:
    """What `prune` removed (or, dry, would remove) and what it left because a process held it."""

    removed: tuple[CacheEntry, ...]
    leftovers: tuple[Path, ...]
    busy: tuple[CacheEntry, ...]

    @property
    def freed_bytes(self) -> int:
        return sum(e.size_bytes for e in self.removed) + sum(_size(p) for p in self.leftovers)


def prune(inv: CacheInventory, days: float, *, dry_run: bool = False, now_s: float | None = None) -> Pruned:
    """Remove the entries not loaded for `days` or more (`CacheInventory.stale`) and leftovers as
    old. An entry whose lock another process holds (a compile) is left. A process that loads a
    library the moment it is removed fails to load it and compiles it again."""
    now = time.time() if now_s is None else now_s
    removed, busy = [], []
    for entry in inv.stale(days, now):
        if dry_run:
            removed.append(entry)
        elif _remove_entry(entry):
            removed.append(entry)
        else:
            busy.append(entry)
    old = tuple(p for p in inv.leftovers if _age_days(p, now) >= days)
    if not dry_run:
        for path in old:
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            else:
                _unlink(path)
    return Pruned(tuple(removed), old, tuple(busy))


def _age_days(path: Path, now_s: float) -> float:
    try:
        return max(now_s - path.stat().st_mtime, 0.0) / DAY_S
    except OSError:
        return 0.0


def _remove_entry(entry: CacheEntry) -> bool:
    """Delete an entry's files under its lock (False: another process holds the lock)."""
    lock = entry.folder / f"{entry.name}.lock"
    try:
        with jit.exclusive_lock(lock, 0.0):
            for path in entry.files:
                if path != lock:
                    _unlink(path)
            _unlink(lock)
    except jit.CompileTimeout:
        logger.info("left %s: another process holds its lock", entry.name)
        return False
    return True


def _unlink(path: Path) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


__all__ = ["CacheEntry", "CacheInventory", "Pruned", "inventory", "prune", "DAY_S"]
