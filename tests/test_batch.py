"""`sloshplan batch`: a few scenes (one broken, one infeasible, one duplicate name) on 2 local
workers and on a real Dask LocalCluster; summary.csv / summary.md, per-scene folders, exit codes,
resuming and --force."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
from concurrent.futures import Future
from pathlib import Path

import pytest

from sloshplan.pipeline import scene_batch
from sloshplan.pipeline.scene_batch import (BAD_INPUT, ERROR, NO_PLAN, PLANNED, SKIPPED, SUMMARY_COLUMNS,
                                            SceneJob, batch_exit_code, make_row)

HERE = Path(__file__).resolve().parent
T_END_TOL_S = 1e-6
"""Dask and the local pool run the same deterministic solve: t_end agrees to this (s)."""

GOOD = {"tiny-move": HERE / "scenes/tiny_move.yaml",            # robot: joints + controller files
        "turn-in-place": HERE / "scenes/turn_in_place.yaml"}    # free tray
BROKEN = HERE / "broken_scenes/yaml_syntax.yaml"
INFEASIBLE = HERE / "broken_scenes/eta_limit_infeasible.yaml"


def sloshplan(*args: object, cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    """The CLI in a fresh interpreter, stdout not a terminal (plain progress lines)."""
    return subprocess.run([sys.executable, "-m", "sloshplan.pipeline.cli", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)


def read_summary(outdir: Path) -> dict[str, dict[str, str]]:
    """summary.csv rows keyed by file name."""
    with open(outdir / "summary.csv", newline="") as fh:
        reader = csv.DictReader(fh)
        assert tuple(reader.fieldnames) == SUMMARY_COLUMNS
        return {Path(r["file"]).name: r for r in reader}


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    """The batch's input: a folder with two good scenes, a broken, an infeasible one and a file
    whose scene name duplicates a good one's."""
    d = tmp_path_factory.mktemp("scenes")
    for src in (*GOOD.values(), BROKEN, INFEASIBLE):
        shutil.copy(src, d / src.name)
    shutil.copy(GOOD["turn-in-place"], d / "zz_same_name.yaml")
    return d


@pytest.fixture(scope="module")
def local_batch(scene_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("batch") / "out"
    proc = sloshplan("batch", scene_dir, "-o", out, "--workers", "2", cwd=scene_dir)
    return proc, out


def test_local_batch_summary_folders_and_exit_code(local_batch, scene_dir):
    proc, out = local_batch
    assert proc.returncode == 3, proc.stderr  # a scene had no plan (it outranks the bad inputs)
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    rows = read_summary(out)
    assert set(rows) == {"tiny_move.yaml", "turn_in_place.yaml", "yaml_syntax.yaml",
                         "eta_limit_infeasible.yaml", "zz_same_name.yaml"}
    for file, name in (("tiny_move.yaml", "tiny-move"), ("turn_in_place.yaml", "turn-in-place")):
        row = rows[file]
        assert (row["scene"], row["status"], row["exit_code"]) == (name, PLANNED, "0")
        report = json.loads((out / name / "report.json").read_text())
        assert float(row["t_end_s"]) == report["t_end_s"] > 0
        assert float(row["eta_max_m"]) == pytest.approx(max(c["eta_max_m"] for c in report["verify"]["containers"]))
        assert float(row["eta_max_m"]) <= report["verify"]["eta_limit_m"]
        assert float(row["wall_s"]) > 0 and float(row["solve_time_s"]) > 0
        assert report["verify"]["passed"] and report["outdir"] == str(out / name)
        assert all((out / name / f).is_file() for f in report["export"]["files"])
    assert (out / "tiny-move/controller/tiny-move_joints.txt").is_file()  # the robot's files too
    bad = rows["yaml_syntax.yaml"]
    assert (bad["status"], bad["exit_code"]) == (BAD_INPUT, "2") and "line" in bad["message"]
    infeasible = rows["eta_limit_infeasible.yaml"]
    assert (infeasible["status"], infeasible["exit_code"]) == (NO_PLAN, "3")
    assert "refine" in infeasible["message"] and infeasible["t_end_s"] == ""
    assert sorted(p.name for p in (out / "broken-eta-infeasible").iterdir()) == ["report.json"]
    dup = rows["zz_same_name.yaml"]
    assert (dup["status"], dup["exit_code"]) == (BAD_INPUT, "2") and "turn_in_place.yaml" in dup["message"]
    report = json.loads((out / "turn-in-place/report.json").read_text())
    assert report["scene_file"].endswith("turn_in_place.yaml")  # not overwritten by the duplicate
    # Nothing else in OUTDIR: no folder for the broken file, no partial folders left behind.
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["summary.csv", "summary.md", "tiny-move", "turn-in-place", "broken-eta-infeasible"])
    md = (out / "summary.md").read_text()
    assert "5 scene(s): 2 planned, 1 no plan, 2 bad input. Exit code 3." in md
    assert md.count("\n| ") == 1 + 5  # header + one line per scene
    assert proc.stdout.count("] ") >= 5  # plain progress: a line per scene (stdout is no terminal)


def test_batch_gives_what_run_gives(local_batch, tmp_path):
    """Per scene, the same files and the same plan as `sloshplan run`."""
    _, out = local_batch
    scene = GOOD["turn-in-place"]
    proc = sloshplan("run", scene, "-o", tmp_path / "run", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    ran = json.loads((tmp_path / "run/report.json").read_text())
    batched = json.loads((out / "turn-in-place/report.json").read_text())
    assert batched["t_end_s"] == ran["t_end_s"] and batched["scene_sha256"] == ran["scene_sha256"]
    assert batched["export"]["files"] == ran["export"]["files"]
    assert (out / "turn-in-place/tray.csv").read_bytes() == (tmp_path / "run/tray.csv").read_bytes()


def test_resume_skips_planned_scenes_and_force_plans_again(local_batch, scene_dir, tmp_path):
    _, first = local_batch
    out = tmp_path / "out"
    shutil.copytree(first, out)
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    for name in ("tiny_move.yaml", "turn_in_place.yaml"):
        shutil.copy(scene_dir / name, scenes / name)
    stamp = (out / "turn-in-place/report.json").stat().st_mtime_ns
    proc = sloshplan("batch", scenes, "-o", out, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert {r["status"] for r in read_summary(out).values()} == {SKIPPED}
    assert (out / "turn-in-place/report.json").stat().st_mtime_ns == stamp  # untouched
    # Changed content (even a comment): planned again; the other one is still skipped.
    with open(scenes / "turn_in_place.yaml", "a") as fh:
        fh.write("# changed\n")
    proc = sloshplan("batch", scenes, "-o", out, "--workers", "1", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    rows = read_summary(out)
    assert (rows["turn_in_place.yaml"]["status"], rows["tiny_move.yaml"]["status"]) == (PLANNED, SKIPPED)
    # A folder missing one of its files is no complete plan.
    (out / "tiny-move/tray.csv").unlink()
    proc = sloshplan("batch", scenes / "tiny_move.yaml", scenes / "turn_in_place.yaml", "-o", out,
                     "--workers", "1", cwd=tmp_path)
    rows = read_summary(out)
    assert (rows["tiny_move.yaml"]["status"], rows["turn_in_place.yaml"]["status"]) == (PLANNED, SKIPPED)
    assert (out / "tiny-move/tray.csv").is_file()
    proc = sloshplan("batch", scenes / "turn_in_place.yaml", "-o", out, "--workers", "1", "--force",
                     cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert read_summary(out)["turn_in_place.yaml"]["status"] == PLANNED


def test_dask_local_cluster_gives_the_local_pools_plans(local_batch, scene_dir, tmp_path):
    """A real Dask LocalCluster (2 worker processes): same rows, same t_end to 1e-6 s."""
    pytest.importorskip("distributed")
    _, local_out = local_batch
    out = tmp_path / "dask"
    proc = sloshplan("batch", scene_dir, "-o", out, "--workers", "2", "--scheduler", "local", cwd=tmp_path)
    assert proc.returncode == 3, proc.stderr
    assert "Dask LocalCluster" in proc.stdout
    local, dask = read_summary(local_out), read_summary(out)
    assert set(local) == set(dask)
    for file, row in local.items():
        assert (dask[file]["scene"], dask[file]["status"], dask[file]["exit_code"]) == (
            row["scene"], row["status"], row["exit_code"])
        if row["status"] == PLANNED:
            assert float(dask[file]["t_end_s"]) == pytest.approx(float(row["t_end_s"]), abs=T_END_TOL_S)
            rep = json.loads((out / row["scene"] / "report.json").read_text())
            assert all((out / row["scene"] / f).is_file() for f in rep["export"]["files"])
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in local_out.iterdir())


# ---------------------------------------------------------------------------------------------
# Pieces, without planning
# ---------------------------------------------------------------------------------------------


def test_exit_code_policy():
    ok, skipped = make_row("a", "a.yaml", PLANNED, 0), make_row("b", "b.yaml", SKIPPED, 0)
    bad, none = make_row("c", "c.yaml", BAD_INPUT, 2), make_row("d", "d.yaml", NO_PLAN, 3)
    bug = make_row("e", "e.yaml", ERROR, 1)
    assert batch_exit_code([ok, skipped]) == 0
    assert batch_exit_code([ok, bad]) == 2
    assert batch_exit_code([ok, bad, none]) == 3
    assert batch_exit_code([bad, none, bug, ok]) == 1
    assert batch_exit_code([]) == 0


def test_a_lost_worker_is_an_error_row(tmp_path):
    fut: Future = Future()
    fut.set_exception(RuntimeError("worker died"))
    job = SceneJob(index=0, file="x.yaml", name="x", data=b"", sha256="0", base_dir=str(tmp_path),
                   report_outdir=str(tmp_path / "x"))
    row = scene_batch.collect_result(fut, job, tmp_path)
    assert (row["status"], row["exit_code"]) == (ERROR, 1) and "worker died" in row["message"]
    assert not (tmp_path / "x").exists()


def test_worker_files_cannot_escape_the_scene_folder(tmp_path):
    for rel in ("../evil.txt", "/etc/evil", "a/../../evil"):
        with pytest.raises(scene_batch.SceneError):
            scene_batch.write_scene_output(tmp_path / "x", {rel: b"!"})
    assert list(tmp_path.iterdir()) == []


def test_batch_level_bad_input_is_one_line_exit_2(tmp_path):
    proc = sloshplan("batch", tmp_path / "missing.yaml", "-o", tmp_path / "out", cwd=tmp_path)
    assert proc.returncode == 2 and "missing.yaml" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr
    (tmp_path / "empty").mkdir()
    proc = sloshplan("batch", tmp_path / "empty", "-o", tmp_path / "out", cwd=tmp_path)
    assert proc.returncode == 2 and "no scene files" in proc.stderr
    proc = sloshplan("batch", GOOD["tiny-move"], "-o", tmp_path / "out", "--workers", "0", cwd=tmp_path)
    assert proc.returncode == 2 and "--workers" in proc.stderr
    assert not (tmp_path / "out").exists()


def test_progress_bar_and_plain_lines():
    import io

    from rich.console import Console

    from sloshplan.pipeline.batch_progress import PlainProgress, RichProgress

    rows = [make_row("a", "a.yaml", PLANNED, 0, t_end_s=1.5, wall_s=2.0),
            make_row("b", "b.yaml", NO_PLAN, 3, "no plan in stage refine: [x] infeasible", wall_s=1.0)]
    counts = [{"total": 3, "done": 1, "ok": 1, "failed": 0, "running": 2},
              {"total": 3, "done": 2, "ok": 1, "failed": 1, "running": 1}]
    buf = io.StringIO()
    bar = RichProgress(Console(file=buf, force_terminal=True, width=160))
    bar.start(3, 3, "2 local processes")
    for row, c in zip(rows, counts):
        bar.row(row, c)
    bar.stop()
    text = buf.getvalue()
    for word in ("1 ok", "1 failed", "1 running", "2/3", "ETA", "[x] infeasible", "a: planned t_end 1.5000 s"):
        assert word in text, word
    lines: list[str] = []
    plain = PlainProgress(lines.append)
    plain.start(3, 3, "2 local processes")
    for row, c in zip(rows, counts):
        plain.row(row, c)
    assert lines == ["batch: 3 scene file(s), 3 to plan, on 2 local processes",
                     "[1/3] a: planned t_end 1.5000 s wall 2.0 s",
                     "[2/3] b: no plan wall 1.0 s (no plan in stage refine: [x] infeasible)"]


def test_a_worker_process_that_dies_costs_only_its_own_scene(tmp_path):
    """The pool breaks; the unfinished scenes are planned again alone: one error row, the rest fine."""
    import batch_crash_job

    scenes = tmp_path / "scenes"
    scenes.mkdir()
    text = GOOD["turn-in-place"].read_text()
    for name in ("a-ok", "b-ok", "crash-me", "d-ok", "e-ok"):
        (scenes / f"{name}.yaml").write_text(text.replace("name: turn-in-place", f"name: {name}"))
    res = scene_batch.run_scene_batch([scenes], tmp_path / "out", workers=2,
                                      job_fn=batch_crash_job.crash_or_answer)
    status = {r["scene"]: (r["status"], r["exit_code"]) for r in res.rows}
    assert status.pop("crash-me") == (ERROR, 1)
    assert set(status.values()) == {(PLANNED, 0)} and len(status) == 4
    assert res.exit_code == 1
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "a-ok", "b-ok", "d-ok", "e-ok", "summary.csv", "summary.md"]


def test_a_scene_whose_worker_never_returns_ends_as_an_error_row_at_its_watchdog(tmp_path, monkeypatch):
    """A job still running WATCHDOG_FACTOR x budget.max_run_s + WATCHDOG_GRACE_S after it started
    ends its worker: one error row naming the watchdog, the other scenes planned, the batch ends."""
    import time

    import batch_crash_job

    monkeypatch.setattr(scene_batch, "WATCHDOG_GRACE_S", 1.0)  # the limit is worked out here, in the client
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    text = GOOD["turn-in-place"].read_text() + "\nbudget: {max_run_s: 1.0}\n"
    for name in ("a-ok", "hang-me", "c-ok"):
        (scenes / f"{name}.yaml").write_text(text.replace("name: turn-in-place", f"name: {name}"))
    t0 = time.perf_counter()
    res = scene_batch.run_scene_batch([scenes], tmp_path / "out", workers=2, job_fn=batch_crash_job.hang_or_answer)
    wall = time.perf_counter() - t0
    rows = {r["scene"]: r for r in res.rows}
    assert (rows["hang-me"]["status"], rows["hang-me"]["exit_code"]) == (ERROR, 1)
    assert "watchdog's 3 s" in rows["hang-me"]["message"], rows["hang-me"]["message"]
    assert {rows[n]["status"] for n in ("a-ok", "c-ok")} == {PLANNED}
    assert wall < 120.0  # twice the 3 s watchdog (in the pool, then alone) and the pools' start-up; not 3600 s


def test_a_hung_scene_on_a_dask_local_cluster_ends_as_an_error_row(tmp_path, monkeypatch):
    """The LocalCluster's workers are the batch's own processes: the watchdog ends the hung one,
    Dask starts it again and gives the task up after its allowed failures; the rest plans."""
    pytest.importorskip("distributed")
    import batch_crash_job

    monkeypatch.setattr(scene_batch, "WATCHDOG_GRACE_S", 1.0)
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    text = GOOD["turn-in-place"].read_text() + "\nbudget: {max_run_s: 1.0}\n"
    for name in ("a-ok", "hang-me"):
        (scenes / f"{name}.yaml").write_text(text.replace("name: turn-in-place", f"name: {name}"))
    res = scene_batch.run_scene_batch([scenes], tmp_path / "out", workers=2, scheduler="local",
                                      job_fn=batch_crash_job.hang_or_answer)
    rows = {r["scene"]: r for r in res.rows}
    assert (rows["hang-me"]["status"], rows["a-ok"]["status"]) == (ERROR, PLANNED), rows
    assert "KilledWorker" in rows["hang-me"]["message"], rows["hang-me"]["message"]


def test_a_dangling_link_or_fifo_in_a_scene_folder_is_a_bad_input_row_not_left_out(tmp_path):
    """Only regular files were picked from a folder: a dangling `scene.yaml` link or a FIFO was
    skipped without a row. Now each is a bad-input row naming it; a folder named *.yaml is not a scene."""
    import os

    import batch_crash_job

    scenes = tmp_path / "scenes"
    scenes.mkdir()
    (scenes / "a-ok.yaml").write_text(GOOD["turn-in-place"].read_text().replace("name: turn-in-place", "name: a-ok"))
    (scenes / "dangling.yaml").symlink_to(tmp_path / "gone.yaml")
    os.mkfifo(scenes / "pipe.yaml")
    (scenes / "folder.yaml").mkdir()
    res = scene_batch.run_scene_batch([scenes], tmp_path / "out", workers=1, job_fn=batch_crash_job.crash_or_answer)
    rows = {Path(r["file"]).name: r for r in res.rows}
    assert set(rows) == {"a-ok.yaml", "dangling.yaml", "pipe.yaml"}
    assert rows["a-ok.yaml"]["status"] == PLANNED
    assert rows["dangling.yaml"]["status"] == BAD_INPUT and "no such scene file" in rows["dangling.yaml"]["message"]
    assert rows["pipe.yaml"]["status"] == BAD_INPUT and "not a regular file" in rows["pipe.yaml"]["message"]
    assert res.exit_code == 2


def test_workers_that_would_not_fit_the_memory_are_bad_input(tmp_path, monkeypatch):
    """The pool is sized before it starts: min(--workers, scenes) processes of WORKER_PEAK_MB each
    against the memory available; one process always goes (as `sloshplan run`)."""
    from sloshplan.errors import SceneError
    from sloshplan.pipeline import runner

    mb = runner.WORKER_PEAK_MB
    runner.check_local_memory(3, available_mb=3 * mb)
    runner.check_local_memory(1, available_mb=0.0)
    monkeypatch.setattr(runner, "available_memory_mb", lambda: None)  # the machine's memory unknown
    runner.check_local_memory(10_000)  # not checked
    with pytest.raises(SceneError, match=r"--workers: 4 worker processes need about .* use --workers 3 or fewer"):
        runner.check_local_memory(4, available_mb=3.5 * mb)
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    text = GOOD["turn-in-place"].read_text()
    for name in ("a", "b", "c"):
        (scenes / f"{name}.yaml").write_text(text.replace("name: turn-in-place", f"name: {name}"))
    monkeypatch.setattr(runner, "available_memory_mb", lambda: 2.5 * mb)
    with pytest.raises(SceneError, match="use --workers 2 or fewer") as info:
        scene_batch.run_scene_batch([scenes], tmp_path / "out", workers=1000)
    assert info.value.key == "--workers"
    assert not (tmp_path / "out").exists()
