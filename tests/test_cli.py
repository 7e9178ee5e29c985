"""The `sloshplan` command line as a user runs it: exit codes, one-line errors, nothing written.

Bad input (tests/broken_scenes/) exits 2 with ONE line on stderr that names the key or file, no
traceback, and writes nothing; scenes that no plan can satisfy exit 3 with report.json saying why
and no controller file; `simulate` rejects bad CSVs with exit 2.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from sloshplan.pipeline import cli

HERE = Path(__file__).resolve().parent
BROKEN = HERE / "broken_scenes"
SCENES = HERE / "pipeline_scenes"

# broken scene -> a word its one-line error must contain (the key or the file's problem)
BAD_INPUT = {
    "wrong_type.yaml": "container.radius_m",
    "unknown_key.yaml": "container.colour",
    "negative_radius.yaml": "container.radius_m",
    "nan_value.yaml": "slosh.eta_limit_m",
    "nan_point.yaml": "motion.control_points_m",
    "missing_key.yaml": "slosh",
    "yaml_syntax.yaml": "line",
    "empty.yaml": "empty",
    "overlapping.yaml": "tray.row.pitch_m",
    "coincident_points.yaml": "motion.points_m",
    "fill_above_wall.yaml": "fill_height_m",
    "volume_holds_start.yaml": "motion.points_m[1]",
    "optimize_fixed_path.yaml": "motion.optimize_path",
}


def sloshplan(*args: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run the CLI in a fresh interpreter (as the console script does)."""
    return subprocess.run([sys.executable, "-m", "sloshplan.pipeline.cli", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)


def _one_line(stderr: str) -> str:
    assert "Traceback" not in stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    return lines[0]


def test_every_broken_scene_is_listed():
    assert sorted(p.name for p in BROKEN.glob("*.yaml")) == sorted(
        [*BAD_INPUT, "unreachable_point.yaml", "eta_limit_infeasible.yaml"])


@pytest.mark.parametrize("name", sorted(BAD_INPUT))
def test_bad_scene_exits_2_with_one_line_and_writes_nothing(tmp_path, monkeypatch, name):
    monkeypatch.chdir(tmp_path)  # the default OUTDIR out/<name> would land here
    for args in (["run", str(BROKEN / name)], ["run", str(BROKEN / name), "-o", str(tmp_path / "o")]):
        res = CliRunner().invoke(cli.app, args)
        assert res.exit_code == 2, res.stderr
        assert res.exception is None or isinstance(res.exception, SystemExit)
        line = _one_line(res.stderr)
        assert BAD_INPUT[name] in line and name in line
        assert res.stdout == ""
        assert list(tmp_path.iterdir()) == []  # neither OUTDIR nor anything else


@pytest.mark.parametrize("name", ["wrong_type.yaml", "unknown_key.yaml"])
def test_bad_scene_through_the_real_entry_point(tmp_path, name):
    proc = sloshplan("run", BROKEN / name, cwd=tmp_path)
    assert proc.returncode == 2
    assert BAD_INPUT[name] in _one_line(proc.stderr)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("command", ["run", "batch"])
def test_a_bad_compile_wait_is_bad_input_before_anything_runs(tmp_path, monkeypatch, command):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("SLOSHPLAN_COMPILE_WAIT_S", "soon")
    scene = HERE.parent / "data" / "scenes" / "semicircle.yaml"
    res = CliRunner().invoke(cli.app, [command, str(scene), "-o", str(tmp_path / "o")])
    assert res.exit_code == 2, res.stderr
    assert "SLOSHPLAN_COMPILE_WAIT_S" in _one_line(res.stderr) and res.stdout == ""
    assert list(tmp_path.iterdir()) == []


def test_missing_scene_file_exits_2(tmp_path):
    proc = sloshplan("run", tmp_path / "nope.yaml", cwd=tmp_path)
    assert proc.returncode == 2
    assert "nope.yaml" in _one_line(proc.stderr)
    assert list(tmp_path.iterdir()) == []


def test_check_and_schema(tmp_path):
    ok = sloshplan("check", HERE.parent / "data" / "scenes" / "trajectory_1a_8.yaml", cwd=tmp_path)
    assert ok.returncode == 0 and ok.stdout.startswith("ok:") and ok.stderr == ""
    bad = sloshplan("check", BROKEN / "unknown_key.yaml", cwd=tmp_path)
    assert bad.returncode == 2 and "container.colour" in _one_line(bad.stderr)
    schema = sloshplan("schema", cwd=tmp_path)
    assert schema.returncode == 0
    doc = json.loads(schema.stdout)
    assert {"name", "tray", "container", "motion", "slosh"} <= set(doc["properties"])
    assert list(tmp_path.iterdir()) == []


def test_outdir_that_is_not_ours_exits_2(tmp_path):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.tex").write_text("keep me")
    proc = sloshplan("run", HERE.parent / "data" / "scenes" / "trajectory_1a_8.yaml", "-o", tmp_path / "mine",
                     cwd=tmp_path)
    assert proc.returncode == 2 and "OUTDIR" in _one_line(proc.stderr)
    assert sorted(p.name for p in (tmp_path / "mine").iterdir()) == ["thesis.tex"]


# --- simulate --------------------------------------------------------------------------------

def _motion_csv(path: Path, *, header: str = "t_s,x_m,y_m,z_m,theta_rad", t=None, nan: bool = False) -> Path:
    t = np.linspace(0.0, 1.0, 101) if t is None else t
    x = 0.1 * (1 - np.cos(np.pi * t)) / 2
    data = np.column_stack([t, x, 0 * t, 0 * t + 1.0, 0 * t])
    if nan:
        data[50, 1] = np.nan
    np.savetxt(path, data, delimiter=",", header=header, comments="")
    return path


@pytest.mark.parametrize("case", ["missing_column", "non_monotonic", "nan", "missing_file"])
def test_simulate_bad_csv_exits_2(tmp_path, case):
    pytest.importorskip("sloshplan.pipeline.simulate")
    src = tmp_path / "motion.csv"
    if case == "missing_column":
        t = np.linspace(0, 1, 11)
        np.savetxt(src, np.column_stack([t, t, t, t]), delimiter=",", header="t_s,x_m,y_m,z_m", comments="")
    elif case == "non_monotonic":
        t = np.linspace(0.0, 1.0, 101)
        t[40], t[41] = t[41], t[40]
        _motion_csv(src, t=t)
    elif case == "nan":
        _motion_csv(src, nan=True)
    before = sorted(p.name for p in tmp_path.iterdir())
    proc = sloshplan("simulate", src, "--radius-m", "0.035", "--fill-height-m", "0.04", "-o", tmp_path / "eta.csv",
                     cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert "motion.csv" in _one_line(proc.stderr)
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no eta.csv


def test_simulate_bad_offsets_exit_2(tmp_path):
    pytest.importorskip("sloshplan.pipeline.simulate")
    src = _motion_csv(tmp_path / "motion.csv")
    proc = sloshplan("simulate", src, "--radius-m", "0.035", "--fill-height-m", "0.04", "--offsets-m", "0.1;x,y",
                     "-o", tmp_path / "eta.csv", cwd=tmp_path)
    assert proc.returncode == 2 and "--offsets-m" in _one_line(proc.stderr)
    assert not (tmp_path / "eta.csv").exists()


def test_simulate_writes_one_column_per_container(tmp_path):
    pytest.importorskip("sloshplan.pipeline.simulate")
    src = _motion_csv(tmp_path / "motion.csv")
    proc = sloshplan("simulate", src, "--radius-m", "0.035", "--fill-height-m", "0.04",
                     "--offsets-m", "-0.045,0;0.045,0", "--model", "NL", "-o", tmp_path / "eta.csv", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    lines = (tmp_path / "eta.csv").read_text().splitlines()
    assert lines[0] == "t_s,eta_0_m,eta_1_m"
    eta = np.loadtxt(tmp_path / "eta.csv", delimiter=",", skiprows=1)
    assert eta[-1, 0] >= 1.0 + 3.0 - 1e-9  # at least 3 s of rest after the motion
    assert np.max(eta[:, 1:]) > 0


# --- internal errors and wiring (in-process) ---------------------------------------------------

def test_internal_error_is_one_line_with_a_hint(monkeypatch):
    import sloshplan.pipeline.run as run_mod

    def bug(*args, **kwargs):
        raise RuntimeError("something broke")

    monkeypatch.setattr(run_mod, "plan_and_export", bug)
    res = CliRunner().invoke(cli.app, ["run", "x.yaml"])
    assert res.exit_code == 1
    line = _one_line(res.stderr)
    assert "RuntimeError: something broke" in line and "--debug" in line
    res = CliRunner().invoke(cli.app, ["--debug", "run", "x.yaml"])
    assert isinstance(res.exception, RuntimeError)  # the traceback is there with --debug


def test_bench_passes_full_and_out_dir(monkeypatch, tmp_path):
    import types

    seen = {}
    fake = types.ModuleType("sloshplan.pipeline.bench")
    fake.run_bench = lambda *, full, out_dir: seen.update(full=full, out_dir=out_dir) or {}
    monkeypatch.setitem(sys.modules, "sloshplan.pipeline.bench", fake)
    res = CliRunner().invoke(cli.app, ["bench", "--full", "-o", str(tmp_path / "b")])
    assert res.exit_code == 0, res.stderr
    assert seen == {"full": True, "out_dir": tmp_path / "b"}
    res = CliRunner().invoke(cli.app, ["bench"])
    assert seen["full"] is False


# --- the real pipeline: exit 0 with every file, exit 3 with report.json only -------------------

def _report_only(out: Path) -> dict:
    assert sorted(p.name for p in out.iterdir()) == ["report.json"]  # no controller, no joints.csv
    rep = json.loads((out / "report.json").read_text())
    assert rep["status"] == "failed" and rep["exit_code"] == 3 and rep["why"]
    return rep


def test_unreachable_point_exits_3_with_report(tmp_path):
    out = tmp_path / "out"
    proc = sloshplan("run", BROKEN / "unreachable_point.yaml", "-o", out, cwd=tmp_path)
    assert proc.returncode == 3, proc.stderr
    line = _one_line(proc.stderr)
    assert "report.json" in line
    rep = _report_only(out)
    assert rep["failed_stage"] == "joints" and rep["error"]["type"] == "UnreachableError"
    assert 0.0 <= rep["error"]["s"] <= 1.0  # names the path parameter
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_eta_limit_too_small_exits_3_with_report(tmp_path):
    out = tmp_path / "out"
    proc = sloshplan("run", BROKEN / "eta_limit_infeasible.yaml", "-o", out, cwd=tmp_path, timeout=900)
    assert proc.returncode == 3, proc.stderr
    _one_line(proc.stderr)  # solver warnings from C++ do not reach the terminal
    rep = _report_only(out)
    assert rep["failed_stage"] == "refine"
    assert rep["stages"]["timing"]["status"] == "ok" and rep["stages"]["refine"]["status"] == "failed"


def test_small_robot_scene_end_to_end(tmp_path):
    out = tmp_path / "out" / "small-robot"  # the default OUTDIR: out/<scene name>/
    proc = sloshplan("run", SCENES / "small_robot.yaml", cwd=tmp_path, timeout=900)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    assert "t_end" in proc.stdout and "out/small-robot" in proc.stdout
    rep = json.loads((out / "report.json").read_text())
    assert rep["verify"]["passed"] is True
    assert rep["t_end_s"] >= rep["timing"]["t_end_s"]  # never below the kinematic bound
    for c in rep["verify"]["containers"]:
        assert c["eta_max_m"] <= rep["verify"]["eta_limit_m"]
        assert c["eta_residual_max_m"] <= rep["verify"]["residual_limit_m"]
    rows = np.loadtxt(out / "controller" / "small-robot_joints.txt", delimiter=";")
    assert rows.shape == (int(np.ceil(500 * (1.0 + rep["t_end_s"]) - 1e-9)) + 1, 6)
    _, joints = (out / "joints.csv").read_text().splitlines()[0], np.loadtxt(out / "joints.csv", delimiter=",",
                                                                              skiprows=1)
    # The controller file is in degrees with +0.6 rad on joint 1 (export.controller_units, joint_offsets_rad).
    assert np.allclose(rows[0], np.degrees(joints[0, 1:] + np.r_[0.6, 0, 0, 0, 0, 0]), atol=1e-6)
    assert {"tray.csv", "joints.csv", "run.mcap", "report.json", "plots", "controller"} <= {
        p.name for p in out.iterdir()}


def test_readme_scene_is_valid(tmp_path):
    """The scene walk-through in README.md is a scene `check` accepts (the README stays true)."""
    readme = (HERE.parent / "README.md").read_text()
    block = readme.split("```yaml\n", 1)[1].split("```", 1)[0]
    (tmp_path / "readme.yaml").write_text(block)
    res = CliRunner().invoke(cli.app, ["check", str(tmp_path / "readme.yaml")])
    assert res.exit_code == 0, res.stderr
    assert res.stdout.startswith("ok:")


@pytest.mark.parametrize("args, word", [
    (["run"], "scene"),
    (["simulate", "m.csv", "--radius-m", "abc", "--fill-height-m", "0.04", "-o", "eta.csv"], "--radius-m"),
    (["simulate", "m.csv", "-o", "eta.csv"], "--radius-m"),
    (["nosuchcommand"], "nosuchcommand"),
])
def test_usage_errors_are_one_line_exit_2(tmp_path, args, word):
    proc = sloshplan(*args, cwd=tmp_path)
    assert proc.returncode == 2
    assert word in _one_line(proc.stderr)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
@pytest.mark.parametrize("scene", [HERE.parent / "data" / "scenes" / "experiment_2.yaml",
                                   HERE / "scenes" / "volumes.yaml"], ids=lambda p: p.stem)
def test_joint_velocity_bound_holds_between_ocp_nodes_at_export(tmp_path, scene):
    """These scenes ride joint_1's velocity limit; the 500 Hz re-check once found 1.0003x."""
    out = tmp_path / "out"
    proc = sloshplan("run", scene, "-o", out, cwd=tmp_path, timeout=900)
    assert proc.returncode == 0, proc.stderr
    rep = json.loads((out / "report.json").read_text())
    peaks = rep["export"]["joint_peaks"]["qd_ratio_max"]
    assert max(peaks) <= 1.0
    assert any((out / "controller").iterdir())
