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
from typing import Callable, Sequence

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


@dataclass(frozen=True)
class Prepared:
    """What `prepare` did: the scenes it planned (name, t_end in s) and the native builds."""

    scenes: tuple[tuple[str, float], ...]
    builds: tuple[NativeBuild, ...]


def prepare(scene_files: Sequence[Path], echo: Callable[[str], None] | None = None) -> Prepared:
    """Plan every scene (raises its SceneError, or the plan's error), then build every compiled
    library the plans used with `jit.NATIVE_FLAGS` (raises SloshplanError when gcc fails);
    `echo` hears of each build before it starts (they take minutes). Every compile is waited for
    (`jit.compile_wait`): preparing is what they are for."""
    with jit.compile_wait(math.inf):
        return _prepare(scene_files, echo)


def _prepare(scene_files: Sequence[Path], echo: Callable[[str], None] | None) -> Prepared:
    scenes = [(Path(file), load_scene(file)) for file in scene_files]  # every file valid before planning
    planned = []
    refine.clear_compiled()  # problems kept in memory would not be asked for again
    verify.clear_compiled()
    with jit.recording() as used:
        for file, scene in scenes:
            result = run(scene, base_dir=file.resolve().parent, baselines=False)
            if result.error is not None:
                raise result.error
            planned.append((scene.name, float(result.t_end_s or 0.0)))
    builds = []
    for entry in used:
        if not entry.library.exists():  # asked for but not compiled (no compiler, over budget)
            continue
        if echo is not None and not jit.native_path(entry.library).exists():
            echo(f"native build: compiling {entry.tag} ({' '.join(jit.NATIVE_FLAGS)}) ...")
        t0 = time.perf_counter()
        try:
            path, already = jit.build_native(entry)
        except RuntimeError as exc:
            raise SloshplanError(f"the native build of {entry.library.name} failed: {exc}") from exc
        builds.append(NativeBuild(entry.tag, path, not already, time.perf_counter() - t0))
    return Prepared(tuple(planned), tuple(builds))


__all__ = ["prepare", "Prepared", "NativeBuild"]
