"""A damaged compile cache never crashes a run: a library cut short, one that is not a library
or one built for another machine is built again instead of loaded (loading a cut-short library
kills the process with SIGBUS), and a bounds file that does not read is written again."""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import yaml

from sloshplan import jit
from sloshplan.elf import host_identity, library_damage
from sloshplan.stages.ocp.path_problem import BOUNDS_KEYS, load_bounds

needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler")
needs_elf = pytest.mark.skipif(host_identity() is None, reason="this Python is not an ELF program")

SCENES = Path(__file__).resolve().parent.parent / "data" / "scenes"
RUN_GUARD_S = 600.0
"""A child process that runs longer than this is taken as hung (a plan here takes seconds)."""
SOURCE = "double twice(double x) { return 2.0 * x; }\n" + "".join(
    f"double f{i}(double x) {{ return x * {i}.25 + {i}; }}\n" for i in range(300))
"""Enough C that its library has many pages past the first: a cut-short copy loses some."""


def _library(tmp_path: Path, monkeypatch) -> Path:
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path / "cache"))
    library, hit = jit.keyed_library("t", "damage", lambda: SOURCE)
    assert not hit and library_damage(library) is None
    return library


@needs_gcc
@needs_elf
def test_a_whole_library_passes_and_every_damage_is_named(tmp_path, monkeypatch):
    library = _library(tmp_path, monkeypatch)
    data = library.read_bytes()
    other = tmp_path / "other.so"
    for keep in (0, 10, 63, 4096, len(data) // 2, len(data) - 1):
        other.write_bytes(data[:keep])
        reason = library_damage(other)
        assert reason is not None and ("cut short" in reason or "no ELF header" in reason), (keep, reason)
    other.write_bytes(np.random.default_rng(0).bytes(len(data)))
    assert "no ELF header" in library_damage(other)
    machine = struct.unpack_from("<H", data, 18)[0]
    other.write_bytes(data[:18] + struct.pack("<H", machine ^ 0x00FF) + data[20:])
    assert "another machine" in library_damage(other)
    assert "unreadable" in library_damage(tmp_path / "missing.so")
    other.write_bytes(data)
    assert library_damage(other) is None


@needs_gcc
@needs_elf
@pytest.mark.parametrize("damage", ["cut short", "not a library", "another machine"])
def test_a_damaged_library_is_built_again_and_the_build_loads(tmp_path, monkeypatch, damage):
    """In a child process: with the damage of this case in the cache, `keyed_library` builds the
    library again (not a hit) and the library it returns loads and computes."""
    library = _library(tmp_path, monkeypatch)
    data = library.read_bytes()
    broken = {"cut short": data[: len(data) // 2],
              "not a library": b"\0" * len(data),
              "another machine": data[:18] + bytes([data[18] ^ 0xFF]) + data[19:]}[damage]
    library.write_bytes(broken)
    child = textwrap.dedent(f"""
        import ctypes
        from sloshplan import jit
        library, hit = jit.keyed_library("t", "damage", lambda: {SOURCE!r})
        twice = ctypes.CDLL(str(library)).twice
        twice.restype, twice.argtypes = ctypes.c_double, [ctypes.c_double]
        print(hit, twice(21.0))
    """)
    out = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, timeout=RUN_GUARD_S,
                         env={**os.environ, "SLOSHPLAN_CACHE_DIR": str(library.parent)})
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["False", "42.0"]
    assert "removing it, to build it again" in out.stderr
    assert library_damage(library) is None


def test_a_bounds_file_that_does_not_read_is_none(tmp_path):
    path = tmp_path / "lib.npz"
    assert load_bounds(path) is None  # not there
    arrays = {k: np.arange(3.0) + i for i, k in enumerate(BOUNDS_KEYS)}
    np.savez(path, **arrays)
    got = load_bounds(path)
    assert got is not None and all(np.array_equal(got[k], arrays[k]) for k in BOUNDS_KEYS)
    for damaged in (path.read_bytes()[:100], np.random.default_rng(1).bytes(5000), b""):
        path.write_bytes(damaged)
        assert load_bounds(path) is None
    np.savez(path, lbx=np.zeros(2))  # a key missing
    assert load_bounds(path) is None
    np.savez(path, **{**arrays, "lbx": np.array([object()], dtype=object)})  # pickled objects
    assert load_bounds(path) is None


def _run(scene: Path, out: Path, cache: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "SLOSHPLAN_CACHE_DIR": str(cache), jit.COMPILE_WAIT_ENV: "inf",
           "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "sloshplan.pipeline.cli", "run", str(scene), "-o", str(out)],
                          capture_output=True, text=True, timeout=RUN_GUARD_S, env=env)


@needs_gcc
@needs_elf
@pytest.mark.slow
def test_a_run_over_a_damaged_cache_plans_verifies_and_mends_it(tmp_path):
    """`sloshplan run` of a compiled shape, then the same run with its OCP library cut short and
    its bounds file garbled: exit 0, verified, the same t_end, the library compiled again."""
    data = yaml.safe_load((SCENES / "semicircle.yaml").read_text())
    data["optimizer"].update({"n_intervals": 24, "jit": "on", "solver": "ipopt"})
    data.setdefault("export", {})["plots"] = False
    scene = tmp_path / "small.yaml"
    scene.write_text(yaml.safe_dump(data))
    cache = tmp_path / "cache"
    first = _run(scene, tmp_path / "first", cache)
    assert first.returncode == 0, first.stderr[-2000:]
    library = Path(json.loads((tmp_path / "first" / "report.json").read_text())
                   ["stages"]["refine"]["diagnostics"]["ocp_library"])
    assert library.parent == cache
    library.write_bytes(library.read_bytes()[: library.stat().st_size // 3])
    library.with_suffix(".npz").write_bytes(b"not a bounds file")
    second = _run(scene, tmp_path / "second", cache)
    assert second.returncode == 0, second.stderr[-2000:]
    reports = [json.loads((tmp_path / name / "report.json").read_text()) for name in ("first", "second")]
    assert [r["status"] for r in reports] == ["planned", "planned"]
    assert reports[1]["t_end_s"] == pytest.approx(reports[0]["t_end_s"], rel=1e-9)
    assert reports[1]["stages"]["refine"]["diagnostics"]["ocp_build"] == "compiled"
    assert library_damage(library) is None and load_bounds(library.with_suffix(".npz")) is not None


def test_a_garbled_or_huge_rate_log_gives_a_finite_estimate(tmp_path):
    log = tmp_path / jit.COMPILE_RATE_LOG
    default = jit.compile_estimate_s(100.0, ("-O1",), tmp_path)
    assert default == pytest.approx(100.0 * jit.DEFAULT_RATE_S_PER_KB)
    log.write_bytes(np.random.default_rng(2).bytes(3000) + b"\n100 -5e9 -O1\n100 nan -O1\n100 inf -O1\n")
    assert jit.compile_estimate_s(100.0, ("-O1",), tmp_path) == default  # nothing usable in it
    # A log far longer than what is read: only its last lines count, the first one read whole or not at all.
    log.write_text("1000 1e12 -O1\n" * 20000 + "1000 2e9 -O1\n" * 10)
    assert log.stat().st_size > 2 * jit.RATE_LOG_TAIL_BYTES
    assert jit.compile_estimate_s(100.0, ("-O1",), tmp_path) == pytest.approx(100.0 * 2e9 * 1e-9 / 1000)


@pytest.mark.parametrize("below", ["", "sub"])
def test_a_cache_folder_that_cannot_be_made_is_bad_input_naming_it(tmp_path, below):
    a_file = tmp_path / "a_file"
    a_file.write_text("not a folder")
    out = subprocess.run([sys.executable, "-m", "sloshplan.pipeline.cli", "run", str(SCENES / "trajectory_1a_4.yaml"),
                          "-o", str(tmp_path / "out")], capture_output=True, text=True, timeout=RUN_GUARD_S,
                         env={**os.environ, jit.CACHE_DIR_ENV: str(a_file / below) if below else str(a_file)})
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and jit.CACHE_DIR_ENV in lines[0] and "is not a folder" in lines[0], out.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("value, expected", [("~/cache", "home/cache"), ("  ~/cache  ", "home/cache"),
                                             ("", "home/.cache/sloshplan/jit"), ("   ", "home/.cache/sloshplan/jit")])
def test_the_cache_folder_reads_a_leading_tilde_as_home(tmp_path, monkeypatch, value, expected):
    # A service's environment file passes "~/cache" as it is: that made a folder named "~" in the working folder.
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    monkeypatch.setenv(jit.CACHE_DIR_ENV, value)
    monkeypatch.chdir(tmp_path)
    assert jit.cache_directory() == tmp_path / expected
    monkeypatch.delenv(jit.CACHE_DIR_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", "~/xdg")
    assert jit.cache_directory() == tmp_path / "home/xdg/sloshplan/jit"
    assert not (tmp_path / "~").exists()
