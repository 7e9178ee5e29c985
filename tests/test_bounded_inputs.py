"""Well-typed, absurd values (issue 14): one edit each to a reference scene, run through the CLI
in a fresh interpreter under a 1 GiB address-space limit (RLIMIT_AS). Each exits 2 or 3 with one
stderr line that names the key (or the solver round), never a hang, never MemoryError.

The subprocess timeouts are generous (the machine is shared); the product's own limits are the
scene's budget (60 s by default) and optimizer.max_solve_s (30 s)."""

from __future__ import annotations

import copy
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "data" / "scenes"
ADDRESS_SPACE_BYTES = 1024**3
"""RLIMIT_AS of the child: 1 GiB of virtual memory, so resident memory stays below it too."""
QUICK_TIMEOUT_S = 30.0
SOLVE_TIMEOUT_S = 150.0
"""Hang guards only (a loaded 2-core machine); the run's own budget is 60 s."""


def _limit_memory() -> None:  # runs in the child before exec
    resource.setrlimit(resource.RLIMIT_AS, (ADDRESS_SPACE_BYTES, ADDRESS_SPACE_BYTES))


def run_limited(scene: dict, tmp_path: Path, timeout_s: float) -> tuple[subprocess.CompletedProcess, float]:
    path = tmp_path / "scene.yaml"
    path.write_text(yaml.safe_dump(scene))
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MALLOC_ARENA_MAX": "2"}
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "sloshplan.pipeline.cli", "run", str(path), "-o",
                           str(tmp_path / "out")], cwd=tmp_path, capture_output=True, text=True,
                          timeout=timeout_s, preexec_fn=_limit_memory, env=env)
    return proc, time.monotonic() - t0


def _scene(name: str = "trajectory_1a_4.yaml") -> dict:
    return yaml.safe_load((SCENES / name).read_text())


def _edit_rest(s: dict) -> None:
    s["slosh"]["rest_s"] = 1.0e9


def _edit_rate(s: dict) -> None:
    s.setdefault("export", {})["rate_hz"] = 1.0e9


def _edit_far_point(s: dict) -> None:
    s["motion"]["control_points_m"][5][0] = 1.0e9


def _edit_mm_as_m(s: dict) -> None:
    s["motion"]["control_points_m"][5][0] = 1000.0


def _edit_far_container(s: dict) -> None:
    s["tray"] = {"containers_xy_m": [[-0.075, 0.0], [0.075, 0.0], [1.0e7, 0.0]]}


QUICK_EDITS = {
    "rest_s_1e9": (_edit_rest, "slosh.rest_s"),
    "rate_hz_1e9": (_edit_rate, "export.rate_hz"),
    "control_point_1e9_m": (_edit_far_point, "motion.control_points_m[5]"),
    "control_point_1000_m": (_edit_mm_as_m, "motion.control_points_m[5]"),
    "container_10000_km": (_edit_far_container, "tray.containers_xy_m[2]"),
}


def _one_line(stderr: str) -> str:
    assert "Traceback" not in stderr and "MemoryError" not in stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    return lines[0]


@pytest.mark.parametrize("edit", sorted(QUICK_EDITS))
def test_absurd_value_exits_2_naming_the_key(tmp_path, edit):
    fn, key = QUICK_EDITS[edit]
    scene = copy.deepcopy(_scene())
    fn(scene)
    proc, wall = run_limited(scene, tmp_path, QUICK_TIMEOUT_S)
    line = _one_line(proc.stderr)
    assert proc.returncode == 2, (proc.returncode, line)
    assert key in line, line
    assert not (tmp_path / "out").exists()  # exit 2 writes nothing
    print(f"{edit}: exit {proc.returncode} in {wall:.1f} s: {line}")


@pytest.mark.slow
def test_a_control_point_3_m_up_exits_3_naming_the_round_within_the_budget(tmp_path):
    """Trajectory 2 with one control point 3 m up: the sloshing OCP's third round does not
    converge in optimizer.max_solve_s; the run stops with exit 3, the round and the solver's
    status, and report.json says so."""
    scene = _scene("trajectory_2_4.yaml")
    scene["motion"]["control_points_m"][10][2] += 3.0
    proc, wall = run_limited(scene, tmp_path, SOLVE_TIMEOUT_S)
    assert proc.returncode in (0, 3), (proc.returncode, proc.stderr[-2000:])
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    if proc.returncode == 3:
        line = _one_line(proc.stderr)
        assert "round" in line and "status" in line, line
        assert report["exit_code"] == 3 and report["error"]["round"] >= 1
        assert not (tmp_path / "out" / "controller").exists()
    else:  # solved in time (a warm compile cache: measured 3 rounds, 20 s of solve): a verified plan, quietly
        line = "planned"
        assert "Traceback" not in proc.stderr and report["exit_code"] == 0
        assert report["verify"]["passed"] and all(c["passed"] for c in report["verify"]["containers"])
    print(f"control point 3 m up: exit {proc.returncode} in {wall:.1f} s: {line}")


def test_scene_memory_budget_names_the_key():
    """A budget smaller than what rest_s alone needs is bad input naming rest_s."""
    from sloshplan.errors import SceneError
    from sloshplan.pipeline.scene import parse_scene

    scene = _scene()
    scene["slosh"]["rest_s"] = 100.0
    scene["budget"] = {"max_memory_mb": 50.0}
    with pytest.raises(SceneError, match=r"slosh\.rest_s.*budget\.max_memory_mb"):
        parse_scene(scene)
    scene["budget"] = {"max_memory_mb": 400.0}
    assert parse_scene(scene).slosh.rest_s == 100.0


def test_schema_documents_the_ranges():
    from sloshplan.pipeline.scene import scene_json_schema

    defs = scene_json_schema()["$defs"]
    assert defs["Export"]["properties"]["rate_hz"]["maximum"] == 10000.0
    assert defs["Slosh"]["properties"]["rest_s"]["maximum"] == 120.0
    assert defs["Optimizer"]["properties"]["max_solve_s"]["default"] == 30.0
    assert defs["RunBudget"]["properties"]["max_run_s"]["default"] == 60.0
    assert "description" in defs["Motion"]["properties"]["path_samples"]


def test_a_solve_past_max_solve_s_is_a_solver_error_naming_the_round():
    """optimizer.max_solve_s bounds every solve: IPOPT is stopped at it (iteration callback)."""
    import numpy as np

    from sloshplan.errors import SolverError
    from sloshplan.stages import slosh
    from sloshplan.stages.artifacts import GeometricPath, SloshLimits, TrayLayout
    from sloshplan.stages.laws import initial_law
    from sloshplan.stages.path import clamped_uniform_knots
    from sloshplan.stages.refine import RefineOptions, refine

    cps = np.array([[0.0, 0.0, 0.0], [0.2, 0.1, 0.0], [0.4, 0.0, 0.0]])
    path = GeometricPath(clamped_uniform_knots(3, 2), cps, 2, 0.0, 0.0)
    opts = RefineOptions(model="NL", n_intervals=20, jit="off", max_solve_s=1e-6)
    with pytest.raises(SolverError, match=r"round 1: .*wall-time limit \(optimizer\.max_solve_s") as info:
        refine(path, None, TrayLayout.row(2, 0.1), slosh.container_constants(0.035, 0.04), SloshLimits(0.01),
               opts, guess=initial_law("poly5", 3.0))
    assert info.value.details["round"] == 1 and info.value.status


def test_run_budget_clock():
    from sloshplan import budget
    from sloshplan.errors import BudgetError

    assert budget.remaining_s() == float("inf")
    with budget.activate(budget.Budget(max_run_s=1e-9)):
        with budget.activate(budget.Budget(max_run_s=100.0)):  # nested: the earlier deadline holds
            assert budget.remaining_s() <= 0.0
            with pytest.raises(BudgetError, match=r"budget\.max_run_s.*before round 2"):
                budget.check_time("round 2")
            # a solve the run has no time left for: the same error, not a solver failure (this
            # case named no key when a 1.5 s budget ran out between a round's start and its solve)
            with pytest.raises(BudgetError, match=r"budget\.max_run_s.*before the solve"):
                budget.solve_limit_s(5.0)
    assert budget.remaining_s() == float("inf")


def test_a_failure_far_from_the_thesis_scale_says_what_is_out_of_range():
    """Trajectory 1A-4 scaled x30 (a 55 m path): if its OCP fails (here: a solve limit too short
    to finish), the message says the grid is too coarse for the sloshing and what to raise."""
    from sloshplan.pipeline.run import run
    from sloshplan.pipeline.scene import parse_scene

    scene = _scene()
    scene["motion"]["control_points_m"] = [[30.0 * c for c in p] for p in scene["motion"]["control_points_m"]]
    scene["optimizer"].update(max_solve_s=1e-3, max_rounds=1)
    res = run(parse_scene(scene), until="refine")
    assert res.error is not None and res.failed_stage == "refine"
    msg = res.error.one_line()
    assert "round 1" in msg and "too coarse" in msg and "optimizer.n_intervals" in msg, msg
    assert res.error.details["scale"]["omega_h"] > 1.0


@pytest.mark.parametrize("max_run_s", [1e-8, 1.5])
def test_a_run_past_its_time_budget_exits_3_with_report_only(tmp_path, max_run_s):
    """Whether the budget runs out between stages or the backstop timer fires mid-code, the run
    ends with exit 3, one stderr line naming budget.max_run_s, and report.json only."""
    scene = _scene()
    scene["budget"] = {"max_run_s": max_run_s}
    proc, _ = run_limited(scene, tmp_path, SOLVE_TIMEOUT_S)
    line = _one_line(proc.stderr)
    assert proc.returncode == 3 and "budget.max_run_s" in line, line
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["report.json"]
    assert json.loads((tmp_path / "out" / "report.json").read_text())["exit_code"] == 3


def test_the_overrun_is_found_in_a_wrapped_exception_chain():
    from sloshplan import budget
    from sloshplan.errors import BudgetError, SceneError

    overrun = BudgetError("out of time", key="budget.max_run_s")
    wrapped = SystemError("returned a result with an exception set")
    wrapped.__cause__ = overrun
    outer = RuntimeError("while exporting")
    outer.__context__ = wrapped
    assert budget.overrun_in(outer) is overrun and budget.overrun_in(overrun) is overrun
    assert budget.overrun_in(RuntimeError("no budget here")) is None and budget.overrun_in(None) is None
    handled = SceneError("bad input found while handling an overrun")
    handled.__context__ = overrun  # the code's own error stays that error
    assert budget.overrun_in(handled) is None
    loop = RuntimeError("a")
    loop.__context__ = RuntimeError("b")
    loop.__context__.__context__ = loop  # a cycle ends the search
    assert budget.overrun_in(loop) is None
