"""`sloshplan bench` with stand-in stages (fast) and once with the real ones (slow)."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from sloshplan.pipeline import bench
from sloshplan.pipeline.run import container_constants_of
from sloshplan.pipeline.scene import load_scene
from sloshplan.stages.artifacts import PathMotion
from sloshplan.stages.laws import initial_law

SOLVE_OURS_S = 0.05
SOLVE_THESIS_S = 2.5


def _fake_runner(scene):
    from sloshplan.stages.path import build_path
    from sloshplan.stages.verify import verify

    path = build_path(scene.motion_spec())
    law = initial_law("poly7", 3.0)
    ver = verify(PathMotion(path, law), scene.tray_layout(), container_constants_of(scene), scene.slosh_limits(),
                 model="NL", rest_s=1.0)
    ref = SimpleNamespace(law=law, verification=ver, rounds=1, solve_time_s=SOLVE_OURS_S, build_time_s=0.01,
                          baselines={"baselines": {"modified_trapezoid": {"gamma_percent": [12.5],
                                                                          "eta_max_m": [0.02]}}})
    rec = SimpleNamespace(name="refine", wall_s=0.1, status="ok")
    return SimpleNamespace(records=(rec,), refinement=ref, path=path, robot_path=None, timing=None, error=None,
                           failed_stage=None)


def _fake_thesis(**kwargs):
    assert kwargs["model"] == "Lp" and kwargs["robot_path"] is None
    assert kwargs["limits"].eta_limit_m == 0.03
    return {"t_end_s": 3.5, "solve_time_s": SOLVE_THESIS_S, "status": "Solve_Succeeded", "iterations": 42,
            "law": initial_law("cubic", 3.5)}


def test_bench_with_stand_ins_writes_json_markdown_and_results(tmp_path):
    results_md = tmp_path / "docs" / "RESULTS.md"
    summary = bench.run_bench(full=True, out_dir=tmp_path / "b", scenes=["semicircle"], sweep=False,
                              runner=_fake_runner, thesis_solver=_fake_thesis, results_md=results_md,
                              echo=lambda s: None)
    rec = summary["scenes"][0]
    assert rec["ours"]["t_end_s"] == pytest.approx(3.0)
    assert rec["thesis_style"]["iterations"] == 42
    assert rec["speed_ratio"] == pytest.approx(SOLVE_THESIS_S / SOLVE_OURS_S)
    # The thesis-style law is checked by the same NL verifier, on every container.
    assert len(rec["thesis_style"]["eta_max_mm"]) == 1 and rec["thesis_style"]["eta_max_mm"][0] > 0
    assert rec["published"]["t_end_s"] == 1.5319
    saved = json.loads((tmp_path / "b" / "bench.json").read_text())
    assert saved["machine"]["cores"] >= 1 and "platform" in saved["machine"]
    md = results_md.read_text()
    assert "| semicircle | 1 | Lp | 3.0000 |" in md
    assert "50.0" in md  # the ratio column
    assert (tmp_path / "b" / "bench.md").read_text() == md
    claims = {c["claim"]: c["holds"] for c in summary["claims"] if c["scene"] == "semicircle"}
    assert claims["t_end <= 1.5319 s (thesis' best of six)"] is False  # 3.0 s is longer
    assert claims[">= 30x faster than the thesis-style formulation (OCP solve, all rounds to an NL-verified plan)"] is True


def test_bench_reports_a_failing_scene_and_goes_on(tmp_path):
    def boom(scene):
        raise RuntimeError("stage crashed")

    summary = bench.run_bench(out_dir=tmp_path, scenes=["semicircle", "trajectory_1a_4"], runner=boom,
                              thesis_solver=_fake_thesis, echo=lambda s: None)
    assert [r["scene"] for r in summary["scenes"]] == ["semicircle", "trajectory_1a_4"]
    assert all("stage crashed" in r["error"] for r in summary["scenes"])
    assert "Failures:" in (tmp_path / "bench.md").read_text()


def test_a_first_run_on_the_virtual_machine_while_compiling_is_the_cold_run_and_the_scene_runs_again(monkeypatch):
    """The bench times compiled problems: a run that planned on the virtual machine because its
    compile went to the background is kept as the cold run, and the scene is run again once the
    background compiles have ended."""
    from sloshplan import jit

    def outcome(build):
        return SimpleNamespace(refinement=SimpleNamespace(build=build))

    vm = outcome({"ocp_build": "virtual machine", "ocp_virtual_machine": True, "ocp_jit_reason": "wait"})
    loaded = outcome({"ocp_build": "loaded"})
    compiling, waits = [True], []

    def wait_for_compiles(timeout_s):  # a compile runs until the bench waits for it
        waits.append(timeout_s)
        if timeout_s > 0.0:
            compiling[0] = False
        return not compiling[0]

    monkeypatch.setattr(jit, "wait_for_compiles", wait_for_compiles)
    runs = iter([vm, loaded])
    rec: dict = {}
    assert bench._timed_run(lambda scene: next(runs), None, rec) is loaded
    assert rec["cold_ocp_build"] == "virtual machine" and rec["cold_wall_s"] >= 0.0
    assert waits == [bench.BACKGROUND_COMPILES_WAIT_S]
    rec, runs = {}, iter([loaded])  # a compiled (or loaded) first run is the record itself
    assert bench._timed_run(lambda scene: next(runs), None, rec) is loaded and "cold_wall_s" not in rec
    refused = outcome({"ocp_build": "virtual machine", "ocp_virtual_machine": True, "ocp_jit_reason": "memory"})
    rec, runs = {}, iter([refused])  # on the virtual machine with no compile to come (memory, no gcc)
    assert bench._timed_run(lambda scene: next(runs), None, rec) is refused and "cold_wall_s" not in rec
    done = outcome({"ocp_build": "virtual machine", "ocp_virtual_machine": True, "ocp_jit_reason": "budget"})
    rec, runs, compiling[0] = {}, iter([done, loaded]), False  # its compile ended before the run did
    assert bench._timed_run(lambda scene: next(runs), None, rec) is loaded and rec["cold_wall_s"] >= 0.0


def test_scene_lists_exist():
    names = {p.stem for p in bench.SCENES_DIR.glob("*.yaml")}
    assert set(bench.QUICK_SCENES) <= names and set(bench.FULL_SCENES) <= names
    for name in bench.FULL_SCENES:
        assert name in bench.PUBLISHED
        load_scene(bench.SCENES_DIR / f"{name}.yaml")


@pytest.mark.slow
def test_bench_real_stages_on_the_semicircle(tmp_path):
    summary = bench.run_bench(out_dir=tmp_path, scenes=["semicircle"], echo=lambda s: None)
    rec = summary["scenes"][0]
    assert "error" not in rec, rec.get("error")
    assert rec["ours"]["passed"] is True
    assert rec["ours"]["eta_max_mm"][0] <= 30.0
    assert rec["thesis_style"]["status"] == "Solve_Succeeded"
    assert np.isfinite(rec["speed_ratio"]) and rec["speed_ratio"] > 0
    assert rec["stages"]["refine"]["status"] == "ok"


# ---------------------------------------------------------------------------------------------
# The sweep's batch runner (pipeline.batch), with a cheap job function
# ---------------------------------------------------------------------------------------------

from sloshplan.pipeline import batch  # noqa: E402


def _cheap_job(job):
    """Stand-in for run_job: t_end grows with the path length and shrinks with the limit."""
    p = job.params
    if job.law == "poly7" and p.index == 3:
        return {"index": p.index, "law": job.law, "ok": False, "t_end_s": None, "status": "SolverError: x"}
    t = p.path_radius_m * np.pi / (1.0 + 10.0 * p.eta_limit_m) + (0.01 if job.law == "cubic" else 0.0)
    return {"index": p.index, "law": job.law, "ok": True, "t_end_s": t}


def _square(x):
    return x * x


def test_parameter_sets_are_77_deterministic_points_in_the_box():
    sets = batch.sweep_parameter_sets()
    assert len(sets) == batch.N_PARAMETER_SETS == 77
    assert sets == batch.sweep_parameter_sets()
    for key, (lo, hi) in batch.SWEEP_BOUNDS.items():
        vals = np.array([getattr(p, key) for p in sets])
        assert lo <= vals.min() and vals.max() <= hi
        assert vals.max() - vals.min() > 0.9 * (hi - lo)  # space-filling
    # First Halton point (1/2, 1/3, 1/5, 1/7) of the box.
    lo, hi = batch.SWEEP_BOUNDS["radius_m"]
    assert sets[0].radius_m == pytest.approx(lo + 0.5 * (hi - lo))
    lo, hi = batch.SWEEP_BOUNDS["eta_limit_m"]
    assert sets[0].eta_limit_m == pytest.approx(lo + (hi - lo) / 7.0)


def test_run_batch_process_pool_keeps_job_order():
    out = batch.run_batch(list(range(20)), _square, executor="process", workers=2, progress=False)
    assert out == [k * k for k in range(20)]


def test_run_batch_reports_a_crashing_job():
    out = batch.run_batch([1, 0, 2], lambda x: 1 / x, executor="serial", progress=False)
    assert out[0] == 1.0 and out[2] == 0.5
    assert out[1]["ok"] is False and "ZeroDivisionError" in out[1]["error"]


def test_optional_executors_fail_cleanly_when_absent():
    import importlib.util

    if importlib.util.find_spec("distributed") is None:
        with pytest.raises(batch.SloshplanImportError, match="distributed"):
            batch.make_executor("dask")
    with pytest.raises(ValueError, match="unknown executor"):
        batch.make_executor("mpi")


def test_sweep_summary_and_table_with_a_cheap_job(tmp_path):
    summary = batch.run_sweep(n_sets=5, executor="serial", progress=False, job_fn=_cheap_job, out_dir=tmp_path)
    assert summary["jobs"] == 30 and summary["failed_jobs"] == 1
    assert summary["complete_sets"] == 4  # set 3 failed for poly7: left out of every total
    sets = [p for p in batch.sweep_parameter_sets(5) if p.index != 3]
    expected = sum(p.path_radius_m * np.pi / (1.0 + 10.0 * p.eta_limit_m) for p in sets)
    assert summary["totals_s"]["linear"] == pytest.approx(expected)
    assert summary["totals_s"]["cubic"] == pytest.approx(expected + 0.04)
    assert summary["best_of_laws_total_s"] == pytest.approx(expected)
    md = (tmp_path / "sweep.md").read_text()
    assert "| thesis t_TOT (s) | 133.45 | 134.08 | 134.66 | 134.41 | 134.52 | 133.70 | - |" in md
    assert json.loads((tmp_path / "sweep.json").read_text())["jobs"] == 30


def test_semicircle_job_is_picklable():
    import pickle

    job = batch.sweep_jobs(n_sets=1, laws=["cubic"])[0]
    assert pickle.loads(pickle.dumps(job)) == job
    path = batch.semicircle_path(job.params.path_radius_m, job.params.gamma_rad)
    assert path.length_m == pytest.approx(np.pi * job.params.path_radius_m, rel=1e-5)


def test_the_replan_bench_plans_again_once_a_new_shape_has_compiled(monkeypatch, tmp_path):
    """bench_replanner: a first plan that solved on the virtual machine while its shape compiled
    is kept as the cold one; the bench waits for the compile and makes a new planner, whose
    first plan (on the library) is the record's."""
    from types import SimpleNamespace

    from sloshplan import jit
    from sloshplan.pipeline import bench_replan, planner

    def result(ocp_build):
        build = {"ocp_build": ocp_build, "ocp_virtual_machine": ocp_build == "virtual machine",
                 "ocp_jit_reason": "wait"}
        pipe = SimpleNamespace(refinement=SimpleNamespace(build=build))
        return SimpleNamespace(ok=True, pipeline=pipe, t_end_s=1.8)

    firsts = iter([result("virtual machine"), result("loaded")])
    made = []

    class FakePlanner:
        scene = SimpleNamespace(motion=SimpleNamespace(control_points_m=[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))

        @classmethod
        def from_scene(cls, file):
            made.append(file)
            return cls()

        def plan(self):
            return next(firsts)

    compiling = [True]

    def wait_for_compiles(timeout_s):
        if timeout_s > 0.0:
            compiling[0] = False
        return not compiling[0]

    monkeypatch.setattr(planner, "Planner", FakePlanner)
    monkeypatch.setattr(jit, "wait_for_compiles", wait_for_compiles)
    rep = bench_replan.bench_replanner(tmp_path / "s.yaml", moves=0)
    assert len(made) == 2 and rep["first_ocp_build"] == "loaded" and rep["cold_first_plan_wall_s"] >= 0.0
    assert "solved on the virtual machine" in "\n".join(bench_replan.replanner_markdown(rep))
    firsts, made[:] = iter([result("loaded")]), []  # a loaded first plan is the record at once
    rep = bench_replan.bench_replanner(tmp_path / "s.yaml", moves=0)
    assert len(made) == 1 and rep["cold_first_plan_wall_s"] is None
