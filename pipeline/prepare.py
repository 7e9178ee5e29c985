"""`sloshplan prepare`: plan scenes once, then build the compiled problems they used for this CPU.

A run compiles a new problem shape with -O1, which keeps the first plan of a shape short. A line
that plans or re-plans one shape for hours gains from a build for its own CPU
(`jit.NATIVE_FLAGS`: about 16 % less per FATROP iteration on matrix_arc), which costs about twice
the compile. `prepare` plans each scene as `run` does (nothing written), then compiles every
library those plans loaded again with the native flags into the cache (`native-<cpu id>/`).
Later runs, batches and `Planner` instances on a machine with the same kind of CPU load the
native builds; other machines sharing the cache keep the -O1 ones.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from sloshplan import jit
from sloshplan.errors import SloshplanError
from sloshplan.pipeline.run import run
from sloshplan.pipeline.scene import load_scene
from sloshplan.stages import refine, verify

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class NativeBuild:
    """One library's native build: its tag, where it is, and whether this call compiled it."""

    tag: str
    path: Path
    compiled: bool
    wall_s: float


PREPARE_PASSES = 4
"""Plans of the scenes at most. A compile past a run's time budget goes on in the background
(the plan solves on the virtual machine meanwhile): `prepare` then waits for it and plans the
scenes again, so that they load it (and may compile the next shape, e.g. after a model switch)."""
PREPARE_COMPILES_WAIT_S = 1800.0
"""How long one pass waits for the background compiles it left (gcc -O1 on a new shape: 15-55 s
here for four containers, 170 s for 32)."""


@dataclass(frozen=True)
class Prepared:
    """What `prepare` did: the scenes it planned (name, t_end in s), the native builds, and the
    libraries the plans asked for that were never built (tag, library file name)."""

    scenes: tuple[tuple[str, float], ...]
    builds: tuple[NativeBuild, ...]
    not_built: tuple[tuple[str, str], ...] = ()


def prepare(scene_files: Sequence[Path], echo: Callable[[str], None] | None = None) -> Prepared:
    """Plan every scene (raises its SceneError, or the plan's error), then build every compiled
    library the plans used with `jit.NATIVE_FLAGS` (raises SloshplanError when gcc fails);
    `echo` hears of each build before it starts (they take minutes). Every compile is waited for
    (`jit.compile_wait`, and a compile past a run's time budget by planning again after it:
    PREPARE_PASSES): preparing is what they are for."""
    with jit.compile_wait(math.inf):
        return _prepare(scene_files, echo)


def _plan_all(scenes: Sequence[tuple[Path, Any]]) -> tuple[list[tuple[str, float]], list[jit.CachedLibrary]]:
    """Plan every scene as `run` does (nothing written); the plans and the libraries they asked for."""
    planned = []
    refine.clear_compiled()  # problems kept in memory would not be asked for again
    verify.clear_compiled()
    with jit.recording() as used:
        for file, scene in scenes:
            result = run(scene, base_dir=file.resolve().parent, baselines=False)
            if result.error is not None:
                raise result.error
            planned.append((scene.name, float(result.t_end_s or 0.0)))
    return planned, list(used)


def _plan_until_compiled(scenes: Sequence[tuple[Path, Any]], echo: Callable[[str], None] | None
                         ) -> tuple[list[tuple[str, float]], list[jit.CachedLibrary]]:
    """Plan the scenes; while a pass left compiles in the background and one of them has put a
    missing library in place, plan again (at most PREPARE_PASSES passes)."""
    for _ in range(PREPARE_PASSES):
        planned, used = _plan_all(scenes)
        missing = [entry for entry in used if not entry.library.exists()]
        if not missing:
            break
        if echo is not None:
            echo(f"waiting for background compiles ({len(missing)} of the libraries the plans asked for "
                 "are not built yet) ...")
        finished = jit.wait_for_compiles(PREPARE_COMPILES_WAIT_S)
        if not finished or not any(entry.library.exists() for entry in missing):
            break  # still compiling, failed, or never started (a second compile a run refused)
    return planned, used


def _prepare(scene_files: Sequence[Path], echo: Callable[[str], None] | None) -> Prepared:
    scenes = [(Path(file), load_scene(file)) for file in scene_files]  # every file valid before planning
    planned, used = _plan_until_compiled(scenes, echo)
    builds, not_built = [], []
    for entry in used:
        if not entry.library.exists():  # asked for but not compiled (no compiler, a failed compile)
            not_built.append((entry.tag, entry.library.name))
            continue
        if echo is not None and not jit.native_path(entry.library).exists():
            echo(f"native build: compiling {entry.tag} ({' '.join(jit.NATIVE_FLAGS)}) ...")
        t0 = time.perf_counter()
        try:
            path, already = jit.build_native(entry)
        except RuntimeError as exc:
            raise SloshplanError(f"the native build of {entry.library.name} failed: {exc}") from exc
        builds.append(NativeBuild(entry.tag, path, not already, time.perf_counter() - t0))
    return Prepared(tuple(planned), tuple(builds), tuple(not_built))


__all__ = ["prepare", "Prepared", "NativeBuild", "PREPARE_PASSES", "PREPARE_COMPILES_WAIT_S"]
