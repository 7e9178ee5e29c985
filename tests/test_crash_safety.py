"""Crash safety of the output folder: a run killed at any moment leaves the previous complete
output (or none), the next run removes the stale `.NAME.partial-*` folder, and concurrent runs
into one OUTDIR never mix their files. Plus determinism: identical scenes give byte-identical
plan files."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from sloshplan.stages.export import PARTIAL_LOCK, atomic_outdir, remove_stale_partials

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
SMALL_ROBOT = HERE / "pipeline_scenes" / "small_robot.yaml"
POLL_S = 0.005
KILL_WAIT_S = 300.0


def _tree(folder: Path) -> dict[str, str]:
    """relative path -> sha256 of every file under `folder`."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _partials(outdir: Path) -> list[Path]:
    return sorted(outdir.parent.glob(f".{outdir.name}.partial-*"))


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "sloshplan.pipeline.cli", *args]


def _small_free_scene(tmp_path: Path) -> Path:
    """Trajectory 1A-4 on a coarse grid with every export (plots and MCAP make the export long)."""
    scene = yaml.safe_load((ROOT / "data" / "scenes" / "trajectory_1a_4.yaml").read_text())
    scene["optimizer"]["n_intervals"] = 40
    scene["slosh"]["rest_s"] = 1.0
    path = tmp_path / "scene.yaml"
    path.write_text(yaml.safe_dump(scene))
    return path


@pytest.mark.slow
def test_sigkill_mid_export_keeps_the_previous_output_and_the_next_run_cleans_up(tmp_path):
    scene = _small_free_scene(tmp_path)
    out = tmp_path / "out"
    first = subprocess.run(_cli("run", str(scene), "-o", str(out)), cwd=tmp_path, capture_output=True,
                           text=True, timeout=KILL_WAIT_S)
    assert first.returncode == 0, first.stderr
    before = _tree(out)
    assert "report.json" in before and "tray.csv" in before

    victim = subprocess.Popen(_cli("run", str(scene), "-o", str(out)), cwd=tmp_path,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + KILL_WAIT_S
    killed_in = None
    while time.monotonic() < deadline and victim.poll() is None:
        parts = _partials(out)
        if parts and (parts[0] / "tray.csv").exists():  # the export is writing its files
            os.kill(victim.pid, signal.SIGKILL)
            killed_in = parts[0]
            break
        time.sleep(POLL_S)
    victim.wait(timeout=60)
    assert killed_in is not None, "the run finished before the export could be caught"
    assert victim.returncode == -signal.SIGKILL
    assert _tree(out) == before  # the previous output, intact
    assert killed_in.exists()  # the killed run's partial folder is left ...

    again = subprocess.run(_cli("run", str(scene), "-o", str(out)), cwd=tmp_path, capture_output=True,
                           text=True, timeout=KILL_WAIT_S)
    assert again.returncode == 0, again.stderr
    assert _partials(out) == []  # ... and the next run removes it
    assert set(_tree(out)) == set(before)


def test_a_live_partial_is_not_removed_a_dead_one_is(tmp_path):
    out = tmp_path / "out"
    with atomic_outdir(out) as tmp:
        (tmp / "report.json").write_text("{}")
        assert (tmp / PARTIAL_LOCK).exists()
        assert remove_stale_partials(out) == []  # its writer (this block) holds the lock
        assert tmp.exists()
    assert not (out / PARTIAL_LOCK).exists() and (out / "report.json").exists()
    stale = tmp_path / ".out.partial-dead"
    stale.mkdir()
    (stale / PARTIAL_LOCK).write_text("")  # nobody holds it: a killed writer's folder
    assert remove_stale_partials(out) == [stale] and not stale.exists()


def test_an_interrupted_swap_is_put_back(tmp_path):
    """Killed between the two renames of the fallback swap: OUTDIR is missing and the previous
    output sits in `.out.old-*`; the next run into OUTDIR restores it before anything else."""
    out = tmp_path / "out"
    old = tmp_path / ".out.old-x"
    old.mkdir()
    (old / "report.json").write_text('{"previous": true}')
    with atomic_outdir(out) as tmp:
        assert (out / "report.json").read_text() == '{"previous": true}'
        (tmp / "report.json").write_text("{}")
    assert (out / "report.json").read_text() == "{}" and not old.exists()


WRITERS = 4
ROUNDS = 10


def test_concurrent_runs_into_one_outdir_never_mix(tmp_path):
    out = tmp_path / "out"
    errors: list[BaseException] = []

    def writer(k: int, barrier: threading.Barrier) -> None:
        try:
            with atomic_outdir(out) as tmp:
                barrier.wait(timeout=30)
                for name in ("tray.csv", "joints.csv", "report.json"):
                    (tmp / name).write_text(f"writer {k}\n")
                    time.sleep(0.001)
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    for _ in range(ROUNDS):
        barrier = threading.Barrier(WRITERS)
        threads = [threading.Thread(target=writer, args=(k, barrier)) for k in range(WRITERS)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert not errors, errors
        contents = {p.read_text() for p in out.iterdir()}
        assert len(contents) == 1 and sorted(p.name for p in out.iterdir()) == ["joints.csv", "report.json",
                                                                               "tray.csv"]
        assert _partials(out) == [] and not list(tmp_path.glob(".out.old-*"))


PLAN_FILES = ("tray.csv", "joints.csv", "controller/small-robot_joints.txt", "controller/joint_trajectory.yaml")


@pytest.mark.slow
def test_identical_scenes_give_byte_identical_plan_files(tmp_path):
    """Two runs of the same robot scene in fresh interpreters: tray.csv, joints.csv and the
    controller files are identical to the byte."""
    trees = []
    for k in range(2):
        out = tmp_path / f"out{k}"
        proc = subprocess.run(_cli("run", str(SMALL_ROBOT), "-o", str(out)), cwd=tmp_path,
                              capture_output=True, text=True, timeout=KILL_WAIT_S)
        assert proc.returncode == 0, proc.stderr
        trees.append(_tree(out))
    for name in PLAN_FILES:
        assert name in trees[0], sorted(trees[0])
        assert trees[0][name] == trees[1][name], name


@pytest.mark.slow
def test_two_runs_into_one_outdir_at_once_leave_one_complete_output(tmp_path):
    """Two different plans (40 and 44 intervals: different t_end) run at the same time into one
    OUTDIR: both succeed and OUTDIR is exactly one of them, its files consistent with its report."""
    scenes = []
    for n in (40, 44):
        scene = yaml.safe_load(_small_free_scene(tmp_path).read_text())
        scene["optimizer"]["n_intervals"] = n
        path = tmp_path / f"scene{n}.yaml"
        path.write_text(yaml.safe_dump(scene))
        scenes.append(path)
    out = tmp_path / "out"
    procs = [subprocess.Popen(_cli("run", str(s), "-o", str(out)), cwd=tmp_path, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True) for s in scenes]
    errs = [p.communicate(timeout=KILL_WAIT_S)[1] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], errs
    report = json.loads((out / "report.json").read_text())
    assert sorted(report["export"]["files"]) == sorted(_tree(out))  # nothing missing, nothing foreign
    rows = (out / "tray.csv").read_text().splitlines()
    assert len(rows) - 1 == report["export"]["rows"]["tray.csv"]
    assert float(rows[-1].split(",")[0]) == report["t_end_s"]  # the CSV belongs to this report
    assert report["scene_file"] in {str(s) for s in scenes}
    assert _partials(out) == [] and not list(tmp_path.glob(".out.old-*"))
