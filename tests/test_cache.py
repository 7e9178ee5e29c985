"""The compile cache's inventory and pruning: libraries unused for long go, with their side files
and native builds; recent ones, and ones whose lock a compile holds, stay."""

from __future__ import annotations

import fcntl
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sloshplan import cache, jit

NOW_S = 1.8e9  # a fixed clock for the ages below
OLD_DAYS, RECENT_DAYS, PRUNE_DAYS = 40.0, 2.0, 30.0
OLD, NEW, GONE = (f"sloshplan_fatrop_{c * 20}" for c in "abc")  # <tag>_<20 hex digits>, as jit names them


def _entry(folder: Path, name: str, age_days: float, sides: tuple[str, ...] = (".npz", ".lock")) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    library = folder / f"{name}.so"
    library.write_bytes(b"\0" * 1000)
    for suffix in sides:
        (folder / f"{name}{suffix}").write_bytes(b"b" * 10 if suffix == ".npz" else b"")
    stamp = NOW_S - age_days * cache.DAY_S
    for path in folder.glob(f"{name}.*"):
        os.utime(path, (stamp, stamp))
    return library


def _layout(root: Path) -> dict[str, Path]:
    native = root / f"{jit.NATIVE_PREFIX}abc123"
    return {
        "old": _entry(root, OLD, OLD_DAYS, (".npz", ".lock", ".0123456789abcdef.nlpsol")),
        "recent": _entry(root, NEW, RECENT_DAYS),
        "old_native": _entry(native, OLD, RECENT_DAYS),  # goes with its -O1 library
        "recent_native": _entry(native, NEW, RECENT_DAYS),
        "orphan_native": _entry(native, GONE, RECENT_DAYS),  # no -O1 library: never loaded
    }


def test_the_inventory_groups_side_files_and_tells_native_builds(tmp_path):
    files = _layout(tmp_path)
    (tmp_path / jit.COMPILE_RATE_LOG).write_text("4000.0 40000000000 -O1\n")
    (tmp_path / f"{jit.SLOT_PREFIX}0.lock").write_text("900\n")  # a compile slot: not a library
    inv = cache.inventory(tmp_path)
    by_path = {e.folder / f"{e.name}.so": e for e in inv.entries}
    assert set(by_path) == set(files.values())
    old = by_path[files["old"]]
    assert old.native_cpu is None and old.finished and old.size_bytes == 1010 and len(old.files) == 4  # .so .npz .lock .nlpsol
    assert old.idle_days(NOW_S) == OLD_DAYS
    assert by_path[files["old_native"]].native_cpu == "abc123"
    assert inv.total_bytes == 5 * 1010 + len("4000.0 40000000000 -O1\n") + len("900\n")


def test_prune_removes_what_was_not_loaded_for_the_given_days_and_the_native_builds_that_go_with_it(tmp_path):
    files = _layout(tmp_path)
    inv = cache.inventory(tmp_path)
    dry = cache.prune(inv, PRUNE_DAYS, dry_run=True, now_s=NOW_S)
    gone = {"old", "old_native", "orphan_native"}
    assert {e.folder / f"{e.name}.so" for e in dry.removed} == {files[k] for k in gone}
    assert all(p.exists() for p in files.values())  # a dry run removes nothing

    done = cache.prune(inv, PRUNE_DAYS, now_s=NOW_S)
    assert done.freed_bytes == 3 * 1010 and not done.busy
    for key, library in files.items():
        assert library.exists() == (key not in gone)
        assert (library.with_suffix(".npz")).exists() == (key not in gone)
    assert not (tmp_path / f"{OLD}.lock").exists() and not list(tmp_path.glob(f"{OLD}.*"))


def test_prune_leaves_a_library_whose_lock_another_holder_has(tmp_path):
    files = _layout(tmp_path)
    with open(tmp_path / f"{OLD}.lock", "a") as held:
        fcntl.flock(held.fileno(), fcntl.LOCK_EX)  # a compile of the same library, say
        pid = os.fork()
        if pid == 0:  # the pruning process is another process, as a second `sloshplan cache` would be
            done = cache.prune(cache.inventory(tmp_path), PRUNE_DAYS, now_s=NOW_S)
            os._exit(0 if [e.name for e in done.busy] == [OLD] else 1)
        _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0
    assert files["old"].exists() and not files["orphan_native"].exists()


def test_old_leftovers_go_and_a_missing_cache_is_empty(tmp_path):
    build = tmp_path / "build-x1"  # a compile's folder, and a write's temporary file, a crash left
    build.mkdir()
    (build / "a.c").write_text("int x;\n")
    tmp = tmp_path / f".{OLD}.0123456789abcdef.nlpsol.4242"
    tmp.write_bytes(b"partial")
    fresh = tmp_path / f".{NEW}.npz.4243"  # a write under way now
    fresh.write_bytes(b"partial")
    stamp = NOW_S - OLD_DAYS * cache.DAY_S
    for path in (build, tmp):
        os.utime(path, (stamp, stamp))
    os.utime(fresh, (NOW_S, NOW_S))
    done = cache.prune(cache.inventory(tmp_path), PRUNE_DAYS, now_s=NOW_S)
    assert set(done.leftovers) == {build, tmp} and not build.exists() and not tmp.exists() and fresh.exists()
    empty = cache.inventory(tmp_path / "none")
    assert empty.entries == () and empty.total_bytes == 0


def test_the_cache_command_shows_the_cache_and_prunes_it(tmp_path):
    files = _layout(tmp_path)
    shift = time.time() - NOW_S  # the layout's ages, against the real clock
    for path in tmp_path.rglob("*.*"):
        os.utime(path, (path.stat().st_mtime + shift,) * 2)
    env = {**os.environ, "SLOSHPLAN_CACHE_DIR": str(tmp_path)}
    cli = [sys.executable, "-m", "sloshplan.pipeline.cli", "cache"]
    shown = subprocess.run(cli, env=env, capture_output=True, text=True, timeout=120)
    assert shown.returncode == 0, shown.stderr
    assert f"cache: {tmp_path} (0.0 MB)" in shown.stdout
    assert "libraries: 2 -O1, 0 native for this CPU, 3 native for other CPUs" in shown.stdout
    assert "not built" not in shown.stdout
    (tmp_path / "sloshplan_ipopt_0123456789abcdef0123.npz").write_bytes(b"b")  # its compile still runs
    compiling = subprocess.run(cli, env=env, capture_output=True, text=True, timeout=120)
    assert "libraries: 3 -O1" in compiling.stdout and "of these not built (yet): 1" in compiling.stdout
    (tmp_path / "sloshplan_ipopt_0123456789abcdef0123.npz").unlink()
    assert all(p.exists() for p in files.values())
    pruned = subprocess.run([*cli, "--prune-days", str(PRUNE_DAYS)], env=env, capture_output=True, text=True,
                            timeout=120)
    assert pruned.returncode == 0, pruned.stderr
    assert "removed: 3 libraries and 0 leftovers of unfinished writes not used for 30 days" in pruned.stdout
    assert files["recent"].exists() and not files["old"].exists()
    bad = subprocess.run([*cli, "--prune-days", "-1"], env=env, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "--prune-days" in bad.stderr
    alone = subprocess.run([*cli, "--dry-run"], env=env, capture_output=True, text=True, timeout=120)
    assert alone.returncode == 2 and len(alone.stderr.strip().splitlines()) == 1 and "--dry-run" in alone.stderr


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler")
def test_a_cache_hit_marks_the_library_used(tmp_path, monkeypatch):
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    library, hit = jit.keyed_library("k", "shape A", lambda: "int one(void) { return 1; }\n")
    assert not hit
    stamp = time.time() - OLD_DAYS * cache.DAY_S
    os.utime(library, (stamp, stamp))
    assert jit.keyed_library("k", "shape A", lambda: "")[1]
    assert time.time() - library.stat().st_mtime < 60.0
