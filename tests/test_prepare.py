"""`sloshplan prepare`: a scene planned once, its compiled problems built again for this CPU, and
later runs loading those builds (with the same plan)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="native builds need a C compiler")

HERE = Path(__file__).resolve().parent
SEMICIRCLE = HERE.parent / "data" / "scenes" / "semicircle.yaml"
N_SMALL = 24
NATIVE_SAME_T_END_REL = 1e-9
"""-O3 -march=native against -O1 builds of the same problem: the same iterations, t_end within
2.5e-12 relative on matrix_arc's 12 re-plans (rounding in the derivatives only)."""


def _small_scene(tmp_path: Path) -> Path:
    """The semicircle with FATROP on a coarse grid (a problem that compiles in seconds)."""
    data = yaml.safe_load(SEMICIRCLE.read_text())
    data["optimizer"].update({"n_intervals": N_SMALL, "jit": "on"})
    path = tmp_path / "small.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _cli(*args: str, env: dict[str, str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sloshplan.pipeline.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)


def _refine_record(outdir: Path) -> dict:
    return json.loads((outdir / "report.json").read_text())["stages"]["refine"]["diagnostics"]


@pytest.mark.slow
def test_prepare_builds_the_scene_problems_for_this_cpu_and_later_runs_load_them(tmp_path):
    scene = _small_scene(tmp_path)
    cache = tmp_path / "cache"
    env = {**os.environ, "SLOSHPLAN_CACHE_DIR": str(cache)}
    env.pop("SLOSHPLAN_NATIVE", None)

    done = _cli("prepare", str(scene), env=env, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "planned: semicircle: t_end" in done.stdout
    builds = [line for line in done.stdout.splitlines() if line.startswith("native build: sloshplan_fatrop:")]
    # one problem per model the rounds used (the semicircle: L_p, then NL after its check)
    assert builds and all("(compiled in" in b for b in builds), done.stdout
    assert done.stdout.count("native build: compiling sloshplan_fatrop") == len(builds)
    native_dirs = list(cache.glob("native-*"))
    assert len(native_dirs) == 1 and len(list(native_dirs[0].glob("sloshplan_fatrop_*.so"))) == len(builds)

    o1 = _cli("run", str(scene), "-o", str(tmp_path / "o1"), env={**env, "SLOSHPLAN_NATIVE": "0"}, cwd=tmp_path)
    native = _cli("run", str(scene), "-o", str(tmp_path / "native"), env=env, cwd=tmp_path)
    assert o1.returncode == 0 and native.returncode == 0, o1.stderr + native.stderr
    a, b = _refine_record(tmp_path / "o1"), _refine_record(tmp_path / "native")
    assert Path(a["ocp_library"]).parent == cache and Path(b["ocp_library"]).parent == native_dirs[0]
    assert a["ocp_build"] == b["ocp_build"] == "loaded"  # neither run compiled anything
    assert b["t_end_s"] == pytest.approx(a["t_end_s"], rel=NATIVE_SAME_T_END_REL)
    assert b["iterations"] == a["iterations"]
    assert "the build for this CPU" in native.stdout and "the build for this CPU" not in o1.stdout

    again = _cli("prepare", str(scene), env=env, cwd=tmp_path)
    assert again.returncode == 0 and "(already built)" in again.stdout, again.stderr


def test_prepare_of_a_bad_scene_exits_2_with_one_line_and_builds_nothing(tmp_path):
    cache = tmp_path / "cache"
    env = {**os.environ, "SLOSHPLAN_CACHE_DIR": str(cache)}
    good = _small_scene(tmp_path)
    bad = tmp_path / "bad.yaml"
    bad.write_text(good.read_text().replace("radius_m: 0.049", "radius_m: -0.049"))
    done = _cli("prepare", str(good), str(bad), env=env, cwd=tmp_path)  # every file is read before planning
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "container.radius_m" in lines[0] and "Traceback" not in done.stderr
    assert not cache.exists() or not list(cache.glob("native-*"))


def test_prepare_without_compiled_problems_says_there_was_nothing_to_build(tmp_path):
    data = yaml.safe_load(SEMICIRCLE.read_text())
    data["optimizer"].update({"n_intervals": N_SMALL, "jit": "off", "solver": "ipopt"})
    scene = tmp_path / "vm.yaml"
    scene.write_text(yaml.safe_dump(data))
    cache = tmp_path / "cache"
    env = {**os.environ, "SLOSHPLAN_CACHE_DIR": str(cache), "SLOSHPLAN_CASADI_JIT": "0"}
    done = _cli("prepare", str(scene), env=env, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "planned: semicircle" in done.stdout and "native build: none" in done.stdout
    assert not list(cache.glob("native-*"))


@pytest.mark.slow
def test_prepare_waits_for_a_compile_that_went_to_the_background_and_builds_it(tmp_path):
    """On a fresh machine a big shape's compile is estimated past the run's time budget, so the
    plan solves on the virtual machine and gcc goes on in the background. `prepare` waits for
    it, plans again on the library, and builds that natively (before: it built nothing and said
    nothing of it). The slow rates in the cache's rate log stand in for the big shape."""
    from sloshplan import jit

    scene = _small_scene(tmp_path)
    cache = tmp_path / "cache"
    cache.mkdir()
    slow = f"{2 * jit.RATE_MIN_KB:.0f} {10**12} -O1\n"  # 10 s per kB of C at -O1: any OCP is "minutes"
    (cache / jit.COMPILE_RATE_LOG).write_text(slow * jit.RATE_SAMPLES)
    env = {**os.environ, "SLOSHPLAN_CACHE_DIR": str(cache)}
    env.pop("SLOSHPLAN_NATIVE", None)

    done = _cli("prepare", str(scene), env=env, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "waiting for background compiles" in done.stdout, done.stdout
    builds = [line for line in done.stdout.splitlines() if line.startswith("native build: sloshplan_fatrop:")]
    assert builds and all("(compiled in" in b for b in builds), done.stdout
    assert ": not built (" not in done.stdout
    native_dirs = list(cache.glob("native-*"))
    assert len(native_dirs) == 1 and len(list(native_dirs[0].glob("sloshplan_fatrop_*.so"))) == len(builds)
