"""CasADi just-in-time compilation settings shared by the stages.

CasADi's shell compiler writes its C source and objects into the working directory unless told
otherwise; here they go into one private temporary folder per process, removed at exit.
"""

from __future__ import annotations

import atexit
import contextlib
import contextvars
import hashlib
import logging
import math
import os
import platform
import shlex
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, Iterator

from sloshplan import budget, switches
from sloshplan.elf import library_damage
from sloshplan.errors import SceneError
from sloshplan.outputs import check_output_folder

logger = logging.getLogger(__name__)

COMPILE_BUDGET_SHARE = 0.5
"""A compile may take this share of what is left of the run's time budget; past it the run goes
on without the library (CasADi's virtual machine) and the compile finishes in the background."""
COMPILE_WAIT_ENV = "SLOSHPLAN_COMPILE_WAIT_S"
"""How long a run waits for a compile it has not got (s, or inf: as long as COMPILE_BUDGET_SHARE
of its time budget allows). A longer one starts in the background at once and the run solves on
CasADi's virtual machine meanwhile; the next run of the problem loads the library."""
COMPILE_WAIT_DEFAULT_S = 5.0
"""The default of COMPILE_WAIT_ENV. The OCP of a new problem shape is 1.5-5.5 MB of C, 15-55 s
of gcc -O1 on the 2-core machine (ur5_waypoints 17.1 s, matrix_arc about 55 s), while its whole
first run on the virtual machine took 3.0 s (ur5_waypoints) to 9.2 s (matrix_arc) over the
reference scenes; the sloshing check's RK4 step (a few kB) compiles in well under a second."""
_COMPILE_WAIT: contextvars.ContextVar[float | None] = contextvars.ContextVar("compile_wait_s", default=None)


def compile_wait_s() -> float:
    """The wait for compiles in force (s): `compile_wait`'s, else COMPILE_WAIT_ENV's, else the
    default. Raises SceneError naming COMPILE_WAIT_ENV when it is not a number >= 0 or inf."""
    chosen = _COMPILE_WAIT.get()
    if chosen is not None:
        return chosen
    raw = os.environ.get(COMPILE_WAIT_ENV, "").strip()
    if not raw:
        return COMPILE_WAIT_DEFAULT_S
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not value >= 0.0:  # also NaN
        raise SceneError(f"{COMPILE_WAIT_ENV}={raw!r}: seconds >= 0, or inf", key=COMPILE_WAIT_ENV)
    return value


@contextlib.contextmanager
def compile_wait(seconds: float) -> Iterator[None]:
    """Inside: runs wait up to `seconds` for a compile (math.inf: as long as their time budget
    allows), whatever COMPILE_WAIT_ENV says. For callers that want the compiled problem now: a
    planner about to re-plan the same shape many times, `sloshplan prepare`, the benchmarks."""
    if not seconds >= 0.0:
        raise ValueError(f"compile_wait: seconds >= 0, not {seconds!r}")
    token = _COMPILE_WAIT.set(float(seconds))
    try:
        yield
    finally:
        _COMPILE_WAIT.reset(token)


@lru_cache(maxsize=1)
def jit_directory() -> str:
    """A private temporary folder for this process' compiled functions (removed at exit)."""
    path = tempfile.mkdtemp(prefix="sloshplan-jit-")
    atexit.register(shutil.rmtree, path, ignore_errors=True)
    return path + "/"


def casadi_jit_options(compiler: str = "gcc", flags: list[str] | tuple[str, ...] = ("-O1",)) -> dict[str, Any]:
    """Function options that compile with the system C compiler into `jit_directory()`."""
    return {"jit": True, "compiler": "shell", "jit_cleanup": False, "jit_temp_suffix": True,
            "jit_options": {"compiler": compiler, "flags": list(flags), "directory": jit_directory(),
                            "cleanup": False}}


CACHE_DIR_ENV = "SLOSHPLAN_CACHE_DIR"
"""The environment variable that names the compile cache's folder."""


def cache_directory() -> Path:
    """Where compiled OCP derivative libraries are kept across runs (SLOSHPLAN_CACHE_DIR,
    else $XDG_CACHE_HOME/sloshplan/jit, else ~/.cache/sloshplan/jit). A leading ~ is the home
    folder, as in a shell (a service's environment file does not expand it: a folder named "~"
    in the working directory was made)."""
    root = os.environ.get(CACHE_DIR_ENV, "").strip()
    if root:
        path = Path(os.path.expanduser(root))
    else:
        base = os.environ.get("XDG_CACHE_HOME", "").strip() or os.path.join("~", ".cache")
        path = Path(os.path.expanduser(base)) / "sloshplan" / "jit"
    check_output_folder(path, CACHE_DIR_ENV)
    return path


OCP_JIT_ENV = switches.OCP_JIT_ENV
"""Environment switch of the OCP compile when a scene says `optimizer.jit: auto` (0/off: the
CasADi virtual machine; the test suite sets it)."""


def ocp_jit_wanted(option: str) -> bool:
    """Compile an OCP? `option` is optimizer.jit: on / off, or auto: on unless OCP_JIT_ENV says off."""
    if option != "auto":
        return option == "on"
    return switches.switch(OCP_JIT_ENV) == "on"


def source_version(package_dir: Path, names: tuple[str, ...]) -> str:
    """Hash of the source files `names` (relative to `package_dir`) a generated problem depends on,
    part of its library key: a new version of the code never loads an old library."""
    digest = hashlib.sha256()
    for name in names:
        digest.update((package_dir / name).read_bytes())
    return digest.hexdigest()[:16]


def compile_functions(functions: list[Any], tag: str, *, compiler: str = "gcc",
                      flags: tuple[str, ...] = ("-O1",)) -> tuple[list[Any], dict[str, Any]]:
    """Generate C for CasADi `functions`, compile it once into the disk cache, load it back.

    Returns the loaded functions and diagnostics (cache hit, compile time). Raises RuntimeError
    when no compiler works.
    """
    import casadi as ca

    t0 = time.perf_counter()
    cg = ca.CodeGenerator(tag, {"with_header": False})
    for f in functions:
        cg.add(f)
    library, hit = compiled_library(cg.dump(), tag, compiler=compiler, flags=flags)
    loaded = [ca.external(f.name(), str(library)) for f in functions]
    return loaded, {"jit_cache_hit": hit, "jit_wall_s": time.perf_counter() - t0, "jit_library": str(library)}


def compiled_library(source: str, tag: str, *, compiler: str = "gcc",
                     flags: tuple[str, ...] = ("-O1",)) -> tuple[Path, bool]:
    """Compile C `source` into a shared library in `cache_directory()`, once: its name is a hash
    of the source, the flags and the CasADi version. Returns the library's path and whether it
    was already there (False: this call compiled it). Raises RuntimeError when no compiler works.

    Safe with many processes sharing the cache (batch workers): the library is built in a private
    folder and renamed into place (no process ever loads a partial file), and an exclusive lock
    per library (`<name>.lock`, released by the OS if its holder dies) makes the processes that
    ask for the same library at once wait for the first one's build (within their wait for
    compiles, `compile_wait_s`; else CompileTimeout) instead of compiling it again.
    """
    return _cached_library(tag, _digest(source, compiler, flags), lambda: source, compiler, flags,
                           known_kb=len(source) / 1024.0)


def keyed_library(tag: str, key: str, make_source: Callable[[], str], *, compiler: str = "gcc",
                  flags: tuple[str, ...] = ("-O1",)) -> tuple[Path, bool]:
    """As `compiled_library`, but the library is named by `key` (e.g. a problem's shape and the
    code version) rather than by its source: on a hit the source is never generated."""
    return _cached_library(tag, _digest(key, compiler, flags), make_source, compiler, flags)


def keyed_library_path(tag: str, key: str, *, compiler: str = "gcc", flags: tuple[str, ...] = ("-O1",)) -> Path:
    """Where `keyed_library(tag, key, ...)` keeps its library (there or not yet): a process that
    solved without it can see whether a background compile has put it in place since."""
    return cache_directory() / f"{tag}_{_digest(key, compiler, flags)}.so"


def keyed_compile_running(tag: str, key: str, *, compiler: str = "gcc", flags: tuple[str, ...] = ("-O1",)) -> bool:
    """Whether a compile of `keyed_library(tag, key, ...)` holds its library's lock now (a
    background compile of this process or another one's); False without fcntl."""
    try:
        import fcntl
    except ImportError:
        return False
    return _slot_busy(cache_directory() / f"{tag}_{_digest(key, compiler, flags)}.lock", fcntl)


def _digest(text: str, compiler: str, flags: tuple[str, ...]) -> str:
    import casadi as ca

    return hashlib.sha256("\n".join([text, compiler, *flags, ca.__version__]).encode()).hexdigest()[:20]


def _cached_library(tag: str, digest: str, make_source: Callable[[], str], compiler: str,
                    flags: tuple[str, ...], known_kb: float | None = None) -> tuple[Path, bool]:
    directory = cache_directory()
    library = directory / f"{tag}_{digest}.so"
    for recorder in _RECORDERS:
        if all(entry.library != library for entry in recorder):
            recorder.append(CachedLibrary(tag, library, make_source, compiler))
    if library.exists() and not _discard_damaged(library):
        found = loadable_native(library) or library
        mark_used(*{library, found})
        return found, True
    if shutil.which(compiler) is None:
        raise NotCompiled(f"no C compiler {compiler!r} on PATH", "no compiler")
    _refuse_second_overrun(tag, None if known_kb is None else compile_estimate_s(known_kb, flags, directory))
    directory.mkdir(parents=True, exist_ok=True)
    try:
        with exclusive_lock(directory / f"{tag}_{digest}.lock", _wait_limit_s()) as lock_fd:
            if library.exists() and not _discard_damaged(library):  # built while this one waited
                return library, True
            source = make_source()
            logger.info("compiling %s (%d kB of C) into %s; later runs of the same problem reuse it", tag,
                        len(source) // 1024, directory)
            _build_library(source, tag, library, compiler, flags, lock_fd)
    except CompileTimeout as exc:
        _note_overrun()
        exc.library = library
        raise
    return library, False


# ---------------------------------------------------------------------------------------------
# Native builds: the same library compiled for this CPU (`sloshplan prepare`)
# ---------------------------------------------------------------------------------------------

NATIVE_FLAGS = ("-O3", "-march=native")
"""The flags of a native build. matrix_arc's FATROP problem (5.5 MB of C), its 12 re-plans solved
twice each, alternating between builds, in one process (two such runs): 14.2 / 13.6 ms an
iteration at -O1, 13.7 at -O2, 12.9 at -O3, 13.5 at -O1 -march=native, 12.0 at -O2
-march=native, 11.9 / 11.4 at -O3 -march=native; the same iterations, t_end within 5e-12 s.
gcc took 48, 90, 134, 53, 110 and 111 s (peak memory 0.8-0.9 GB). Too slow for a run's first
plan of a shape; worth it for a line that plans one shape all day."""
NATIVE_ENV = switches.NATIVE_ENV
"""0/off: never load native builds (the -O1 library, as on a machine without them)."""


@dataclass(frozen=True)
class CachedLibrary:
    """A library of the disk cache this process asked for: how to make its C source again."""

    tag: str
    library: Path
    make_source: Callable[[], str]
    compiler: str


_RECORDERS: list[list[CachedLibrary]] = []


@contextlib.contextmanager
def recording() -> Iterator[list[CachedLibrary]]:
    """Yields a list that collects every cache library asked for (loaded or compiled) inside the
    block, once each, in order: what `build_native` can build again. Problems a stage keeps in
    memory are not asked for again (refine.clear_compiled and verify.clear_compiled forget them)."""
    got: list[CachedLibrary] = []
    _RECORDERS.append(got)
    try:
        yield got
    finally:
        _RECORDERS.remove(got)


def recording_active() -> bool:
    """Whether a `recording()` block is open in this process: work that would ask for libraries
    in other processes (refine's multi-start pool), where nothing records them, stays in this one."""
    return bool(_RECORDERS)


@lru_cache(maxsize=1)
def cpu_id() -> str:
    """A short hash of this CPU's model and instruction-set flags: a native build is only ever
    loaded by a CPU with the same ones (a cache shared by cluster nodes holds one per kind)."""
    described = [platform.machine(), platform.processor()]
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith(("model name", "flags", "Features", "CPU part")):
                    described.append(" ".join(line.split()))
                if not line.strip() and len(described) > 2:
                    break  # the first processor describes them all
    except OSError:
        pass
    return hashlib.sha256("\n".join(described).encode()).hexdigest()[:12]


def mark_used(*libraries: Path) -> None:
    """Set the libraries' modification time to now: a library's mtime is when it was last loaded
    (`sloshplan cache --prune-days` removes those unused for long). A read-only cache is left as is."""
    for library in libraries:
        with contextlib.suppress(OSError):
            os.utime(library)


NATIVE_PREFIX = "native-"
"""Native builds for a kind of CPU live in the cache's folder `native-<cpu id>/`."""


def is_native_build(library: str | Path | None) -> bool:
    """Whether the cache library at `library` is a native build (in a `native-<cpu id>/` folder)."""
    return library is not None and Path(library).parent.name.startswith(NATIVE_PREFIX)


def native_path(library: Path) -> Path:
    """Where the native build of cache library `library` goes (one folder per kind of CPU)."""
    return library.parent / f"{NATIVE_PREFIX}{cpu_id()}" / library.name


def loadable_native(library: Path) -> Path | None:
    """The native build of `library` for this CPU if there is one (and NATIVE_ENV allows it)."""
    if switches.switch(NATIVE_ENV) == "off":
        return None
    path = native_path(library)
    return path if path.exists() and not _discard_damaged(path) else None


def _discard_damaged(library: Path) -> bool:
    """Whether the cache library at `library` is damaged (`elf.library_damage`: cut short, not a
    library, another machine's); such a library is removed (with a warning) so that it is built
    again, never loaded: loading a cut-short one kills the process."""
    try:
        seen = library.stat()
    except OSError:
        return False
    reason = library_damage(library)
    if reason is None:
        return False
    logger.warning("the compile cache's %s is %s: removing it, to build it again", library, reason)
    try:
        now = library.stat()
        if (now.st_ino, now.st_dev) == (seen.st_ino, seen.st_dev):  # not replaced by a fresh build since
            library.unlink()
    except OSError as exc:
        logger.warning("could not remove %s (%s)", library, exc)
    return True


def build_native(entry: CachedLibrary) -> tuple[Path, bool]:
    """Compile `entry`'s library again with NATIVE_FLAGS for this CPU (its C source made again)
    and copy its bounds file (`<name>.npz`, the OCP's) next to it; the path and whether it
    was already there. Later `keyed_library` / `compiled_library` calls return it instead of the
    -O1 build. Raises RuntimeError when the compiler fails."""
    target = native_path(entry.library)
    if target.exists() and not _discard_damaged(target):
        return target, True
    if shutil.which(entry.compiler) is None:
        raise NotCompiled(f"no C compiler {entry.compiler!r} on PATH", "no compiler")
    target.parent.mkdir(parents=True, exist_ok=True)
    with exclusive_lock(target.with_suffix(".lock"), _wait_limit_s()) as lock_fd:
        if not target.exists() or _discard_damaged(target):
            source = entry.make_source()
            logger.info("compiling %s (%d kB of C) for this CPU (%s) into %s", entry.tag, len(source) // 1024,
                        " ".join(NATIVE_FLAGS), target.parent)
            _build_library(source, entry.tag, target, entry.compiler, NATIVE_FLAGS, lock_fd)
        for side in entry.library.parent.glob(f"{entry.library.stem}.*"):
            if side.suffix == ".npz" and not (target.parent / side.name).exists():
                _copy_atomically(side, target.parent / side.name)
    return target, False


def _copy_atomically(source: Path, target: Path) -> None:
    tmp = target.with_name(f".{target.name}.{os.getpid()}")
    shutil.copyfile(source, tmp)
    os.replace(tmp, target)


NOT_COMPILED_REASONS = ("wait", "budget", "slots", "memory", "size", "second", "no compiler", "failed")
"""Why a problem was not compiled (`NotCompiled.reason`): the compile (or another process'
compile of it) would take longer than the run's wait for compiles (COMPILE_WAIT_ENV) or than
its time budget allows, every compile slot stayed busy, the machine lacks the memory, its C is
past COMPILE_MAX_KB, an earlier compile of the run went to the background, there is no C
compiler, or gcc failed."""
DEFERRED_REASONS = ("wait", "budget", "slots", "second")
"""The NOT_COMPILED_REASONS after which a compile goes on (or another one first), so that a later
run loads the library; after the others (memory, no compiler, failed) the next run is as this one."""


def deferred(virtual_machine: bool, reason: str | None) -> bool:
    """Whether a problem solves on CasADi's virtual machine (`virtual_machine`) because its C
    compile went on in the background (`reason`, a NOT_COMPILED_REASONS word): built so now or kept
    in memory since, whether or not that compile has ended by now."""
    return bool(virtual_machine) and reason in DEFERRED_REASONS


class NotCompiled(RuntimeError):
    """A library that was not built (or not waited for); `reason`: one of NOT_COMPILED_REASONS."""

    reason: str = "failed"

    def __init__(self, message: str, reason: str | None = None) -> None:
        super().__init__(message)
        if reason is not None:
            if reason not in NOT_COMPILED_REASONS:
                raise ValueError(f"unknown reason {reason!r}")
            self.reason = reason


def not_compiled_reason(exc: BaseException) -> str:
    """The reason of a compile's error (`NotCompiled.reason`; "failed" for any other error)."""
    return exc.reason if isinstance(exc, NotCompiled) else "failed"


class CompileTimeout(NotCompiled):
    """A compile, or the wait for another process' compile, did not fit the run's time budget
    or its wait for compiles (COMPILE_WAIT_ENV); `library`: the cache library it is about."""

    reason = "wait"
    library: Path | None = None


_OVERRUN_IN: list[Any] = []
"""The run budget (`budget.current()`) in which a compile was not waited for: one background
compile per run, the run's later problems (a fallback solver, a model switch) go to the virtual
machine, unless their compile is one the run would wait for (`_refuse_second_overrun`)."""


def _refuse_second_overrun(tag: str, estimate_s: float | None = None) -> None:
    """Refuse a second compile in a run whose first one went to the background, unless its
    `estimate_s` (known when the C source is) is short enough to be waited for."""
    if estimate_s is not None and estimate_s <= ESTIMATE_SKIP_FACTOR * _wait_limit_s():
        return
    if _OVERRUN_IN and _OVERRUN_IN[0] is budget.current():
        raise NotCompiled(f"not compiling {tag}: an earlier compile of this run goes on in the background",
                          "second")


def _note_overrun() -> None:
    if budget.current().max_run_s is not None:  # outside a run there is nothing to protect
        _OVERRUN_IN[:] = [budget.current()]


def _wait_limit_s() -> float:
    """How long a compile (or the wait for another process' compile) may take: the wait for
    compiles (`compile_wait_s`), at most a share of what is left of the run's time budget."""
    return max(min(COMPILE_BUDGET_SHARE * budget.remaining_s(), compile_wait_s()), 0.0)


def _budget_binds() -> bool:
    """Whether the run's time budget, not the wait for compiles, bounds `_wait_limit_s()`."""
    return COMPILE_BUDGET_SHARE * budget.remaining_s() <= compile_wait_s()


def _wait_reason() -> str:
    """What bounds `_wait_limit_s()`, as a NOT_COMPILED_REASONS entry."""
    return "budget" if _budget_binds() else "wait"


def _wait_bound() -> str:
    """What bounds `_wait_limit_s()`, for messages."""
    if _wait_reason() == "budget":
        return "the run's time budget"
    return f"the {compile_wait_s():g} s a run waits for a compile ({COMPILE_WAIT_ENV})"


COMPILE_RATE_LOG = "compile_rates.log"
"""In the cache directory: one line per finished compile, "<kB of C> <nanoseconds> <flags>"."""
RATE_MIN_KB = 64.0
"""Compiles of less C than this are not used for the rate (gcc's start-up dominates them)."""
RATE_SAMPLES = 8
"""The estimate uses the slowest of the last this many rates (s per kB) of the same flags."""
DEFAULT_RATE_S_PER_KB = 0.010
"""gcc -O1 on CasADi's generated C before this machine has a measured rate (s per kB): 10.3 and
9.4 ms/kB measured for experiment_1a's 4.2 MB on a shared 2-core machine."""
ESTIMATE_SKIP_FACTOR = 1.5
"""A run does not wait for a compile estimated at more than this times the wait it may afford:
it goes on at once on the virtual machine while the compile runs in the background."""


def compile_estimate_s(kb: float, flags: tuple[str, ...], directory: Path) -> float:
    """Seconds a compile of `kb` kB of C with `flags` takes on this machine: kB times the slowest
    of the last RATE_SAMPLES measured rates (s/kB) in `directory`'s rate log, or times
    DEFAULT_RATE_S_PER_KB before there is one."""
    lines = _tail(directory / COMPILE_RATE_LOG, RATE_LOG_TAIL_BYTES).splitlines()
    key = " ".join(flags)
    rates = []
    for line in lines:
        parts = line.split(maxsplit=2)
        try:
            size, ns = float(parts[0]), float(parts[1])
        except (IndexError, ValueError):
            continue
        if size >= RATE_MIN_KB and 0.0 < ns < math.inf and (parts[2] if len(parts) > 2 else "") == key:
            rates.append(ns * 1e-9 / size)
    return kb * (max(rates[-RATE_SAMPLES:]) if rates else DEFAULT_RATE_S_PER_KB)


RATE_LOG_TAIL_BYTES = 65536
"""Only the end of the rate log is read (its last lines are the ones used)."""


def _tail(path: Path, max_bytes: int) -> str:
    """The whole lines in the last `max_bytes` of a text file ('' when it cannot be read; bytes
    that are not UTF-8 replaced)."""
    try:
        with open(path, "rb") as fh:
            start = max(0, fh.seek(0, 2) - max_bytes)
            fh.seek(start)
            text = fh.read(max_bytes).decode("utf-8", errors="replace")
    except OSError:
        return ""
    return text.partition("\n")[2] if start > 0 else text


COMPILE_MB_BASE = 200.0
COMPILE_MB_PER_KB = 0.16
"""gcc's peak memory for a compile of `kb` kB of CasADi's C: COMPILE_MB_BASE + COMPILE_MB_PER_KB
* kb (MB of 2^20 bytes, as budget.BYTES_PER_MB). Measured peak RSS at -O1: 692 MB for 3701 kB
of C (a 4-container FATROP problem), 2948 MB for 19738 kB (32 containers); 0.8-0.9 GB at -O3
-march=native for matrix_arc's 5.5 MB. The line lies 14 % above the two -O1 points."""
MEMORY_SHARE = 0.8
"""A compile starts only if its estimate, plus those of the compiles already running from this
cache, fits in this share of the memory the machine (or its cgroup) has available."""
SLOT_PREFIX = "compile-slot-"
"""In the cache directory: `compile-slot-<i>.lock`, one lock per compile that may run at once
(`compile_slots()`); the holder writes its memory estimate (MB) into it."""


def compile_memory_mb(kb: float) -> float:
    """gcc's estimated peak memory (MB) for `kb` kB of C (COMPILE_MB_BASE, COMPILE_MB_PER_KB)."""
    return COMPILE_MB_BASE + COMPILE_MB_PER_KB * kb


def compile_slots() -> int:
    """How many compiles from one cache may run at once: one per CPU this process may use."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except (AttributeError, OSError):
        return max(os.cpu_count() or 1, 1)


MEMINFO = "/proc/meminfo"
CGROUP_DIR = "/sys/fs/cgroup"
"""Where `available_memory_mb` reads the machine's and this process' cgroup (v2) memory."""


def available_memory_mb() -> float | None:
    """Memory the machine has available now (MemAvailable), or less if this process' cgroup
    (v2) allows less; None where neither can be read."""
    found: list[float] = []
    with contextlib.suppress(OSError, ValueError, IndexError):
        with open(MEMINFO) as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    found.append(float(line.split()[1]) / 1024.0)
    with contextlib.suppress(OSError, ValueError):
        with open(f"{CGROUP_DIR}/memory.max") as fh:
            limit = fh.read().strip()
        with open(f"{CGROUP_DIR}/memory.current") as fh:
            current = float(fh.read().strip())
        if limit != "max":
            found.append((float(limit) - current) / (1024.0 * 1024.0))
    return min(found) if found else None


class CompileRefused(NotCompiled):
    """A compile was not started: the machine has not the memory it needs."""

    reason = "memory"


COMPILE_MAX_KB = 32768.0
"""C past this size (kB) is not compiled at all: the problem stays on CasADi's virtual machine.
The reference shapes are 1.5-5.5 MB of C, 32 constrained containers 19.7 MB (3 GB of gcc, minutes);
a 1000-waypoint point-to-point scene made 66 MB, and its background gcc held 6.5 GB and a core for
more than ten minutes after its run had ended (exit 3)."""


class CompileTooLarge(NotCompiled):
    """A compile was not started: its C is past COMPILE_MAX_KB."""

    reason = "size"


@contextlib.contextmanager
def compile_slot(directory: Path, need_mb: float, wait_s: float) -> Iterator[int | None]:
    """Hold one of `compile_slots()` compile slots of `directory` for a compile estimated at
    `need_mb` MB, waiting at most `wait_s` for a free one; yields its locked descriptor (None
    without fcntl) for the compiler to inherit, as the library's lock.

    Raises CompileRefused when `need_mb` plus the estimates of the compiles holding the other
    slots exceeds MEMORY_SHARE of `available_memory_mb()`, and CompileTimeout when no slot frees
    up in time. The parent's descriptor is closed on exit; a detached compiler keeps the slot."""
    try:
        import fcntl
    except ImportError:
        yield None
        return
    deadline = time.monotonic() + wait_s
    while True:
        try:
            fd, others = _take_slot(directory, fcntl)
        except OSError as exc:  # a file system without locks: no slots, the memory check alone
            logger.warning("no compile slot in %s (%s): going on without one", directory, exc)
            _check_memory(need_mb, 0.0)
            yield None
            return
        if fd is not None:
            break
        if time.monotonic() >= deadline:
            raise CompileTimeout(f"all {compile_slots()} compile slots of {directory} stayed busy "
                                 f"for the {wait_s:.1f} s the run could wait", "slots")
        time.sleep(LOCK_POLL_S)
    try:
        _check_memory(need_mb, others)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{need_mb:.0f}\n".encode(), 0)
        yield fd
    finally:
        os.close(fd)


def _check_memory(need_mb: float, others_mb: float) -> None:
    """Raise CompileRefused unless `need_mb` plus the running compiles' `others_mb` fits in
    MEMORY_SHARE of the available memory (nothing to check where it cannot be read)."""
    available = available_memory_mb()
    if available is not None and need_mb + others_mb > MEMORY_SHARE * available:
        raise CompileRefused(f"a compile needs about {need_mb:.0f} MB (with the {others_mb:.0f} MB of the "
                             f"compiles running) and {available:.0f} MB are available")


def wait_for_compiles(timeout_s: float, directory: Path | None = None) -> bool:
    """Wait until no compile holds a slot of the cache (`cache_directory()` by default): the
    background compiles this or other processes started. Whether they all ended within
    `timeout_s` (True at once without fcntl). For benchmarks that time compiled problems."""
    try:
        import fcntl
    except ImportError:
        return True
    root = directory if directory is not None else cache_directory()
    deadline = time.monotonic() + timeout_s
    while any(_slot_busy(path, fcntl) for path in sorted(root.glob(f"{SLOT_PREFIX}*.lock"))):
        if time.monotonic() >= deadline:
            return False
        time.sleep(LOCK_POLL_S)
    return True


def _slot_busy(path: Path, fcntl: Any) -> bool:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)  # released with the descriptor below
        return False
    except BlockingIOError:
        return True
    except OSError:
        return False
    finally:
        os.close(fd)


def _take_slot(directory: Path, fcntl: Any) -> tuple[int | None, float]:
    """The descriptor of a free slot, locked (None: all busy), and the memory estimates (MB)
    the holders of the busy ones wrote."""
    directory.mkdir(parents=True, exist_ok=True)
    mine, others = None, 0.0
    for i in range(compile_slots()):
        fd = os.open(directory / f"{SLOT_PREFIX}{i}.lock", os.O_RDWR | os.O_CREAT, 0o644)
        if mine is None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                mine = fd
                continue
            except BlockingIOError:
                pass
            except OSError:
                os.close(fd)
                raise
        with contextlib.suppress(ValueError):
            others += float(os.pread(fd, 32, 0).decode().strip() or 0.0)
        os.close(fd)
    return mine, others


def _build_library(source: str, tag: str, library: Path, compiler: str, flags: tuple[str, ...],
                   lock_fd: int | None = None) -> None:
    """Compile `source` in a private temporary folder, then rename the result to `library`.

    The compile first takes a compile slot of the cache (`compile_slot`: at most one compile per
    CPU, and none the machine's available memory cannot hold: CompileRefused). It may take the
    run's wait for compiles (`compile_wait_s`), at most COMPILE_BUDGET_SHARE of what is left of
    its time budget: past it (or estimated past it) this raises CompileTimeout (the caller solves
    on CasADi's virtual machine instead) but the compiler goes on, detached, and puts the library
    in place when it is done, so that the next run of the problem finds it. The compiler inherits
    the library's lock (`lock_fd`, into which this writes when the compile expects to be done)
    and its slot and holds them until it is done, so another process asking for the library
    meanwhile waits for this build (within its own wait) instead of starting a second compile.
    """
    kb = max(len(source) / 1024.0, 1e-3)
    if kb > COMPILE_MAX_KB:
        logger.info("not compiling %s: %.0f kB of C, past the %.0f kB this planner compiles", tag, kb, COMPILE_MAX_KB)
        raise CompileTooLarge(f"its C ({kb / 1024:.0f} MB) is past the {COMPILE_MAX_KB / 1024:.0f} MB compiled")
    root = library.parent.parent if is_native_build(library) else library.parent
    estimate = compile_estimate_s(kb, flags, library.parent)
    with compile_slot(root, compile_memory_mb(kb), _wait_limit_s()) as slot_fd:
        held = tuple(fd for fd in (lock_fd, slot_fd) if fd is not None)
        proc = _start_compile(source, kb, tag, library, compiler, flags, held)
    if lock_fd is not None:  # for the processes that will find the library's lock held
        with contextlib.suppress(OSError):
            os.ftruncate(lock_fd, 0)
            os.pwrite(lock_fd, f"{time.time() + estimate:.3f}\n".encode(), 0)
    left = _wait_limit_s()
    bound = _wait_bound()
    if estimate > ESTIMATE_SKIP_FACTOR * left:
        # Past the wait for compiles this is the expected first run of a shape (the run's summary
        # says so); past the time budget it is worth a warning.
        level = logging.WARNING if _budget_binds() else logging.INFO
        logger.log(level, "compiling %s (%.0f kB of C) takes about %.0f s here, more than %s: the run goes on "
                   "without it and it compiles in the background", tag, kb, estimate, bound)
        raise CompileTimeout(f"{compiler} needs about {estimate:.0f} s, more than {bound}", _wait_reason())
    try:
        _, err = proc.communicate(timeout=left if left < float("inf") else None)
    except subprocess.TimeoutExpired:
        logger.warning("compiling %s did not finish within %s; it goes on in the background "
                       "(later runs of this problem load it)", tag, bound)
        raise CompileTimeout(f"{compiler} did not finish within {bound}", _wait_reason()) from None
    if proc.returncode != 0 or not library.exists():
        raise NotCompiled(f"{compiler} failed: {(err or '').strip().splitlines()[:1]}", "failed")


def _start_compile(source: str, kb: float, tag: str, library: Path, compiler: str, flags: tuple[str, ...],
                   held: tuple[int, ...]) -> "subprocess.Popen[str]":
    """Write `source` to a private build folder and start the detached compile (it inherits the
    descriptors `held`); the shell renames the result into place (atomic: no process ever loads a
    partial library), logs the compile's duration to the rate log (also when it finishes in the
    background) and removes the build folder, whether or not this process is still there."""
    work = tempfile.mkdtemp(prefix="build-", dir=library.parent)
    c_file, so_file = os.path.join(work, f"{tag}.c"), os.path.join(work, f"{tag}.so")
    with open(c_file, "w") as fh:
        fh.write(source)
    compile_cmd = " ".join(shlex.quote(a) for a in [compiler, *flags, "-shared", "-fPIC", "-o", so_file, c_file, "-lm"])
    rates = shlex.quote(str(library.parent / COMPILE_RATE_LOG))
    script = (f"t0=$(date +%s%N); {compile_cmd} 2> {shlex.quote(os.path.join(work, 'stderr'))} && mv "
              f"{shlex.quote(so_file)} {shlex.quote(str(library))}; status=$?; "
              f"[ $status -eq 0 ] && echo \"{kb:.1f} $(( $(date +%s%N) - t0 )) {' '.join(flags)}\" >> {rates}; "
              f"cat {shlex.quote(os.path.join(work, 'stderr'))} >&2; rm -rf {shlex.quote(work)}; exit $status")
    return subprocess.Popen(["sh", "-c", script], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, pass_fds=held)


LOCK_POLL_S = 0.05
"""How often a process waiting for another one's compile looks at the lock again (s)."""


def _expected_finish_s(lock_path: Path) -> float:
    """When the compile holding `lock_path` expects to be done (epoch s; its holder writes it,
    see `_build_library`), or -inf when the file says nothing usable."""
    try:
        return float(lock_path.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return -math.inf


@contextlib.contextmanager
def exclusive_lock(path: Path, wait_s: float = float("inf")) -> Iterator[int | None]:
    """Hold an exclusive advisory lock on `path` (fcntl.flock; a no-op where there is no fcntl),
    waiting at most `wait_s` for it; yields the locked file descriptor (None without fcntl).

    Raises CompileTimeout when another process (or the compiler it left running) holds the lock
    longer, or at once when the holder wrote that its compile will not end within `wait_s`
    (`_expected_finish_s`). The lock file stays (holding that time, or nothing); the OS drops the
    lock when every holder of the descriptor (this process, a detached compiler) has exited or
    crashed.
    """
    try:
        import fcntl
    except ImportError:  # not POSIX: write-then-rename alone still keeps the cache consistent
        yield None
        return
    deadline = time.monotonic() + wait_s
    with open(path, "a") as fh:
        while True:
            try:
                fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    raise CompileTimeout(f"another process is still compiling {path.stem} (waited {wait_s:.1f} s, "
                                         f"{_wait_bound()})", _wait_reason()) from None
                left_s = _expected_finish_s(path) - time.time()
                if left_s > ESTIMATE_SKIP_FACTOR * (deadline - time.monotonic()):
                    raise CompileTimeout(f"another process is compiling {path.stem}, about {left_s:.0f} s from done: "
                                         f"more than {_wait_bound()}", _wait_reason()) from None
                time.sleep(LOCK_POLL_S)
            except OSError as exc:  # a file system without locks (NFS without a lock daemon)
                logger.warning("no lock on %s (%s): going on without it (write-then-rename keeps the cache "
                               "consistent; two processes may compile the same library)", path, exc)
                yield None
                return
        # No explicit LOCK_UN: it would release the lock of a detached compiler that inherited
        # the descriptor too; closing this process' copy releases it once that one is gone.
        yield fh.fileno()
