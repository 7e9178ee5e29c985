"""Is a compiled library in the cache whole, and built for this machine? (ELF, read from its headers.)

The compile cache renames every library into place whole, but a cache copied by hand (a prepared
cache carried to a line PC, an interrupted copy), a full disk or a cache shared with another kind
of machine can still hold a library that is cut short or not this machine's. Loading a cut-short
library kills the process (SIGBUS, no message); one for another machine does not load. Both are
told here from the ELF headers (a few hundred bytes), before anything is loaded.
"""

from __future__ import annotations

import struct
import sys
from functools import lru_cache
from pathlib import Path

ELF_MAGIC = b"\x7fELF"
HEADER_BYTES = 64
"""The ELF header of a 64-bit file (a 32-bit one's is 52 bytes)."""
MAX_PROGRAM_HEADERS = 4096
"""More program headers than this is not a library the compiler wrote."""

# e_ident's class and data bytes -> struct byte order and the layouts of the header fields read
# (e_machine, e_phoff, e_shoff, e_phentsize, e_phnum, e_shentsize, e_shnum) and of a program
# header's (p_offset, p_filesz).
_ORDER = {1: "<", 2: ">"}
_LAYOUT = {
    1: {"header": ("18xH8xII6xHHHH", 52), "segment": ("4xI8xI", 32)},
    2: {"header": ("18xH12xQQ6xHHHH", 64), "segment": ("8xQ16xQ", 56)},
}


def _identity(head: bytes) -> tuple[int, int, int] | None:
    """(class, data, machine) of an ELF header, or None when `head` is not one."""
    if len(head) < 20 or head[:4] != ELF_MAGIC or head[4] not in _LAYOUT or head[5] not in _ORDER:
        return None
    (machine,) = struct.unpack_from(_ORDER[head[5]] + "18xH", head)
    return head[4], head[5], machine


@lru_cache(maxsize=1)
def host_identity() -> tuple[int, int, int] | None:
    """(class, data, machine) of this Python's own executable, or None where it is not ELF."""
    try:
        with open(sys.executable, "rb") as fh:
            return _identity(fh.read(HEADER_BYTES))
    except OSError:
        return None


def library_damage(path: Path) -> str | None:
    """Why the library at `path` must not be loaded (cut short, not ELF, built for another
    machine), or None when its headers say it is whole and this machine's. Where this Python is
    not an ELF program (not Linux) nothing is checked and the answer is None."""
    host = host_identity()
    if host is None:
        return None
    try:
        with open(path, "rb") as fh:
            size = fh.seek(0, 2)
            fh.seek(0)
            head = fh.read(HEADER_BYTES)
            found = _identity(head)
            if found is None:
                return "not a shared library (no ELF header)"
            if found != host:
                return (f"built for another machine (ELF class {found[0]}, machine {found[2]}; "
                        f"here {host[0]}, {host[2]})")
            return _extent_damage(fh, head, size)
    except OSError as exc:
        return f"unreadable ({exc.strerror or exc})"


def _extent_damage(fh, head: bytes, size: int) -> str | None:
    """Whether the headers of the ELF file `fh` (`size` bytes) point past its end."""
    order, layout = _ORDER[head[5]], _LAYOUT[head[4]]
    fmt, need = layout["header"]
    if len(head) < need:
        return f"cut short ({size} bytes: less than an ELF header)"
    _, phoff, shoff, phentsize, phnum, shentsize, shnum = struct.unpack_from(order + fmt, head)
    seg_fmt, seg_size = layout["segment"]
    if phnum > MAX_PROGRAM_HEADERS or (phnum and phentsize < seg_size):
        return "damaged (its program headers make no sense)"
    ends = [shoff + shentsize * shnum, phoff + phentsize * phnum]
    fh.seek(phoff)
    table = fh.read(phentsize * phnum)
    if len(table) == phentsize * phnum:
        for k in range(phnum):
            offset, filesz = struct.unpack_from(order + seg_fmt, table, k * phentsize)
            ends.append(offset + filesz)
    end = max(ends)
    if end > size:
        return f"cut short ({size} bytes; its headers reach byte {end})"
    return None


__all__ = ["library_damage", "host_identity"]
