"""`sloshplan.Planner`: plan a scene, re-plan it as its goal moves (issue 10)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from sloshplan import Planner
from sloshplan.errors import SceneError
from sloshplan.pipeline.planner import moved_goal
from sloshplan.pipeline.run import run

SMALL_ROBOT = Path(__file__).resolve().parent / "pipeline_scenes" / "small_robot.yaml"
SEMICIRCLE = Path(__file__).resolve().parent.parent / "data" / "scenes" / "semicircle.yaml"
COMPILE_WAIT_S = 300.0  # the small shape compiles in seconds; a hang fails here, not in CI's timeout
SAME_T_END_REL = 1e-6
"""A re-plan from the previous optimum ends where a plan from scratch of the moved scene ends (the
same local optimum, both solved to the scene's tolerance; measured on matrix_arc: 2e-8)."""


@pytest.fixture(scope="module")
def planner_and_first():
    planner = Planner.from_scene(SMALL_ROBOT)
    return planner, planner.plan()


def test_plan_then_replan_a_moved_goal(planner_and_first, tmp_path):
    planner, first = planner_and_first
    assert first.ok and first.verification.passed and first.t_end_s > 0
    goal = np.asarray(planner.scene.motion.control_points_m[-1]) + [0.02, -0.01, 0.0]
    moved = planner.replan(goal)
    assert moved.ok and moved.verification.passed
    records = {r.name: r for r in moved.pipeline.records}
    assert records["timing"].status == "skipped"  # warm-started: no toppra
    assert moved.pipeline.refinement.history[0]["start"] == "previous plan"
    np.testing.assert_allclose(planner.scene.motion.control_points_m[-1], goal)
    scratch = run(moved_goal(first.scene, goal), base_dir=SMALL_ROBOT.parent)
    assert scratch.ok and scratch.verification.passed
    assert moved.t_end_s == pytest.approx(scratch.law.t_end_s, rel=SAME_T_END_REL)
    # the IK took over the samples before the last span, and its joint path is the one from scratch
    assert 0 < records["joints"].diagnostics["reused_samples"] < moved.pipeline.robot_path.s.size
    assert np.array_equal(moved.pipeline.robot_path.q_rad, scratch.robot_path.q_rad)
    assert moved.pipeline.robot is first.pipeline.robot  # the loaded robot is kept, not read again
    out = moved.export(tmp_path / "moved")
    assert (out / "report.json").exists() and (out / "joints.csv").exists()


def test_an_ipopt_replan_resumes_from_the_last_optimum_and_its_multipliers(monkeypatch):
    """IPOPT keeps its multipliers in the warm start, and a re-plan of the same shape (here the
    same joint rows) starts its first solve from them, as a tightening round does; it still ends
    where a plan from scratch ends."""
    from sloshplan.stages.ocp.solvers import NlpsolAdapter

    planner = Planner.from_scene(SMALL_ROBOT)
    first = planner.plan()
    warm = first.pipeline.refinement.warm
    assert first.pipeline.refinement.history[-1]["solver"] == "ipopt"
    assert warm.multipliers is not None and warm.multipliers.lam_x.size == warm.w.size
    given = []
    solve = NlpsolAdapter.solve

    def recording(self, w0, params, multipliers=None):
        given.append(multipliers is not None)
        return solve(self, w0, params, multipliers)

    monkeypatch.setattr(NlpsolAdapter, "solve", recording)
    goal = np.asarray(planner.scene.motion.control_points_m[-1]) + [0.0, 0.0, -0.01]
    moved = planner.replan(goal)
    assert moved.ok and moved.verification.passed
    assert moved.pipeline.refinement.build["ocp_joint_rows"] == first.pipeline.refinement.build["ocp_joint_rows"]
    assert given[0] and moved.pipeline.refinement.law.diagnostics["warm_start"] == "optimum and multipliers"
    monkeypatch.undo()
    scratch = run(moved_goal(first.scene, goal), base_dir=SMALL_ROBOT.parent)
    assert moved.t_end_s == pytest.approx(scratch.t_end_s, rel=SAME_T_END_REL)


def test_a_bad_goal_is_bad_input(planner_and_first):
    planner, _ = planner_and_first
    with pytest.raises(SceneError, match="goal_m"):
        planner.replan([0.1, 0.2])
    with pytest.raises(SceneError, match="goal_m"):
        planner.replan([0.1, np.nan, 0.3])
    for not_numbers in ("abc", [0.1, None, 0.3], [[0.1], 0.2, 0.3], {"x": 1.0}):
        with pytest.raises(SceneError, match="goal_m"):
            planner.replan(not_numbers)


def test_an_unreachable_goal_is_reported_like_run(planner_and_first):
    planner, _ = planner_and_first
    before = planner.scene
    result = planner.replan([5.0, 5.0, 5.0])
    assert not result.ok and result.error.exit_code == 3
    assert planner.scene is before  # a failed re-plan keeps the last scene


def test_a_replan_whose_warm_start_is_lost_plans_the_moved_scene_from_scratch(planner_and_first, monkeypatch):
    """Past REPLAN_MAX_ITERATIONS (here 1) the start is lost: the moved scene is planned as `run`
    plans it (toppra, then the OCP from its guess), and the result says why the warm start failed."""
    from sloshplan.stages import refine as refine_mod

    planner, first = planner_and_first
    goal = np.asarray(planner.scene.motion.control_points_m[-1]) + [0.01, 0.01, 0.0]
    monkeypatch.setattr(refine_mod, "REPLAN_MAX_ITERATIONS", 1)
    moved = planner.replan(goal)
    assert moved.ok and moved.verification.passed
    assert moved.warm_failure is not None and "round 1" in moved.warm_failure, moved.warm_failure
    assert moved.pipeline.refinement.history[0]["start"] == "guess"
    assert {r.name: r for r in moved.pipeline.records}["timing"].status != "skipped"
    scratch = run(moved_goal(first.scene, goal), base_dir=SMALL_ROBOT.parent)
    assert moved.t_end_s == pytest.approx(scratch.law.t_end_s, rel=SAME_T_END_REL)
    np.testing.assert_allclose(planner.scene.motion.control_points_m[-1], goal)
    monkeypatch.setattr(refine_mod, "REPLAN_MAX_ITERATIONS", 60)
    again = planner.replan(goal + [0.005, 0.0, 0.0])  # from that plan, warm again
    assert again.ok and again.warm_failure is None
    assert again.pipeline.refinement.history[0]["start"] == "previous plan"


def test_an_unreachable_goal_fails_once_not_twice(planner_and_first, monkeypatch):
    """A failure before the OCP (the IK) is not retried from scratch: it would fail the same way."""
    planner, _ = planner_and_first
    calls = []
    real = planner._run
    monkeypatch.setattr(planner, "_run", lambda *a, **k: calls.append(k.get("warm")) or real(*a, **k))
    result = planner.replan([5.0, 5.0, 5.0])
    assert not result.ok and result.warm_failure is None and len(calls) == 1


def test_the_replan_bench_table_says_where_the_wall_went():
    from sloshplan.pipeline.bench_replan import replanner_markdown

    row = {"move_m": 0.02, "ok": True, "wall_s": 0.3, "solve_time_s": 0.2, "t_end_s": 1.8, "passed": True,
           "iterations": [12], "error": None}
    rep = {"scene": "matrix_arc", "moves": [row], "first_plan_wall_s": 5.0, "first_t_end_s": 1.8,
           "median_wall_s": 0.3, "median_solve_s": 0.2, "median_iterations": 12, "all_verified": True,
           "median_breakdown_s": {"ik_s": 0.03, "solve_s": 0.2, "nl_check_s": 0.05, "friction_s": 0.005,
                                  "other_s": 0.015},
           "load_average": {"before": (1.0, 1.5, 2.0), "after": None}}
    text = "\n".join(replanner_markdown(rep))
    assert "IK 0.030, OCP solve 0.200, NL check 0.050, friction check 0.005, the rest 0.015" in text
    assert "before 1.00, 1.50, 2.00" in text and "| 2.0 | 0.300 | 0.200 | 12 | 1.8000 | True |" in text


WALK_TOL_M = 1e-12  # the walk's steps and ball are exact up to rounding


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_the_walk_moves_each_goal_1_to_5_cm_from_the_last_within_5_cm_of_the_first(seed):
    """The re-plan bench's second series: every step of the walk is a goal move of 1-5 cm, the
    steps spread over that range, and no goal leaves the 5 cm ball about the first goal."""
    import numpy as np

    from sloshplan.pipeline.bench_replan import REPLAN_MOVE_RANGE_M, goal_walk

    lo, hi = REPLAN_MOVE_RANGE_M
    start = np.array([0.03, -0.02, 0.025])  # 4.4 cm from the first goal
    walk = goal_walk(start, 12, seed=seed)
    steps = np.linalg.norm(np.diff(np.vstack([start, *walk]), axis=0), axis=1)
    assert len(walk) == 12
    assert np.all(steps >= lo - WALK_TOL_M) and np.all(steps <= hi + WALK_TOL_M)
    assert min(steps) == pytest.approx(lo) and max(steps) == pytest.approx(hi)
    assert all(np.linalg.norm(g) <= hi + WALK_TOL_M for g in walk)
    assert np.array_equal(np.vstack(walk), np.vstack(goal_walk(start, 12, seed=seed)))  # fixed seed: the same walk


def test_the_replan_bench_reports_the_walk_and_a_failed_walk_plan_fails_the_claim():
    from sloshplan.pipeline.bench import native_replan_claims
    from sloshplan.pipeline.bench_replan import replanner_markdown

    walk_rows = [{"move_m": m, "ok": True, "wall_s": 0.2, "solve_time_s": 0.1, "t_end_s": 1.8, "passed": True,
                  "iterations": [10], "error": None} for m in (0.012, 0.047)]
    walk = {"moves": walk_rows, "median_wall_s": 0.2, "median_solve_s": 0.1, "median_iterations": 10,
            "all_verified": True}
    rep = {"scene": "matrix_arc", "moves": [], "first_plan_wall_s": 1.0, "first_t_end_s": 1.8,
           "median_wall_s": 0.14, "median_solve_s": 0.04, "median_iterations": 9, "all_verified": True, "walk": walk}
    text = "\n".join(replanner_markdown(rep))
    assert "each goal 1.2-4.7 cm from the one before" in text and "median wall 0.200 s" in text
    assert [c["holds"] for c in native_replan_claims(rep)] == [True, True, True]
    rep["walk"] = {**walk, "all_verified": False}
    assert [c["holds"] for c in native_replan_claims(rep)] == [True, True, False]


def test_the_native_replan_bench_says_what_prepare_built_and_judges_the_same_targets():
    from sloshplan.pipeline.bench import native_replan_claims
    from sloshplan.pipeline.bench_replan import replanner_markdown

    rep = {"scene": "matrix_arc", "moves": [], "first_plan_wall_s": 1.0, "first_t_end_s": 1.8,
           "median_wall_s": 0.149, "median_solve_s": 0.051, "median_iterations": 12, "all_verified": True,
           "prepare": {"wall_s": 140.0, "builds": [{"tag": "sloshplan_fatrop", "library": "a.so", "compiled": True,
                                                    "wall_s": 133.7},
                                                   {"tag": "sloshplan_verify_rk4", "library": "b.so",
                                                    "compiled": False, "wall_s": 0.0}]}}
    text = "\n".join(replanner_markdown(rep))
    assert "on matrix_arc with native builds" in text
    assert "sloshplan_fatrop compiled in 134 s; sloshplan_verify_rk4 already built" in text
    holds = [c["holds"] for c in native_replan_claims(rep)]
    assert holds == [True, False, True]  # 149 ms <= 150 ms; 51 ms > 50 ms
    assert native_replan_claims(None) == []


def test_native_builds_switch_is_restored_after_the_block(monkeypatch):
    import os

    from sloshplan import jit
    from sloshplan.pipeline.bench_replan import native_builds

    monkeypatch.setenv(jit.NATIVE_ENV, "keep-me")
    with native_builds(False):
        assert os.environ[jit.NATIVE_ENV] == "0"
        with native_builds(True):
            assert os.environ[jit.NATIVE_ENV] == "1"
        assert os.environ[jit.NATIVE_ENV] == "0"
    assert os.environ[jit.NATIVE_ENV] == "keep-me"
    monkeypatch.delenv(jit.NATIVE_ENV)
    with native_builds(True):
        pass
    assert jit.NATIVE_ENV not in os.environ


def test_the_two_builds_alternate_and_are_compared_move_by_move(monkeypatch, tmp_path):
    """bench_replan_builds: prepare once, then -O1 and native series alternating; the native
    record's medians are over both of its series and its ratio pairs the same moves."""
    import os

    from sloshplan import jit
    from sloshplan.pipeline import bench_replan, prepare

    calls = []

    def fake_series(scene_file, *, moves):
        native = os.environ[jit.NATIVE_ENV] == "1"
        calls.append("native" if native else "O1")
        scale = 0.5 if native else 1.0
        rows = [{"move_m": 0.01, "ok": True, "wall_s": 0.3, "solve_time_s": scale * (0.1 + 0.1 * k), "t_end_s": 1.8,
                 "passed": True, "iterations": [10], "breakdown_s": {p: 0.01 for p in (
                     "ik_s", "solve_s", "nl_check_s", "friction_s", "other_s")}, "error": None} for k in range(moves)]
        return {"scene": "s", "first_plan_wall_s": 1.0, "first_t_end_s": 1.8, "moves": rows, "series": 1,
                "load_average": {"before": None, "after": None}}

    monkeypatch.setattr(bench_replan, "bench_replanner", fake_series)
    monkeypatch.setattr(prepare, "prepare", lambda files: prepare.Prepared((("s", 1.8),), ()))
    o1, native = bench_replan.bench_replan_builds(tmp_path / "s.yaml", moves=3, series=2)
    assert calls == ["O1", "native", "O1", "native"]
    assert o1["series"] == native["series"] == 2 and len(native["moves"]) == 6
    assert o1["median_solve_s"] == 0.2 and native["median_solve_s"] == 0.1
    assert native["solve_ratio_median"] == 0.5 and native["prepare"]["builds"] == []


def _compiled_small(source: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[Path, Path]:
    """`source` at 24 intervals with its OCP compiled (a shape that compiles in seconds), a fresh
    compile cache under `tmp_path` (no native builds), nothing compiled in memory: (scene, cache)."""
    from sloshplan import jit
    from sloshplan.stages import refine, verify

    data = yaml.safe_load(source.read_text())
    data["optimizer"].update({"n_intervals": 24, "jit": "on"})
    scene = tmp_path / "small.yaml"
    scene.write_text(yaml.safe_dump(data))
    cache = tmp_path / "cache"
    cache.mkdir()
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(cache))
    monkeypatch.setenv(jit.NATIVE_ENV, "0")
    refine.clear_compiled()
    verify.clear_compiled()
    return scene, cache


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler")
def test_a_planner_waits_for_a_compile_that_went_to_the_background_then_replans_on_it(tmp_path, monkeypatch):
    """A new shape whose compile is estimated past the time budget: the first plan solves on the
    virtual machine while gcc goes on (`compiling`); `wait_until_compiled` waits for it and plans
    again on the library, and the re-plans solve that problem (FATROP) from its optimum. The slow
    rates in the cache's rate log stand in for a big shape."""
    from sloshplan import jit

    scene, cache = _compiled_small(SEMICIRCLE, tmp_path, monkeypatch)
    slow = f"{2 * jit.RATE_MIN_KB:.0f} {10**12} -O1\n"  # 10 s per kB of C at -O1: any OCP is "minutes"
    (cache / jit.COMPILE_RATE_LOG).write_text(slow * jit.RATE_SAMPLES)
    planner = Planner.from_scene(scene)
    first = planner.plan()
    assert first.ok and planner.compiling
    assert first.pipeline.refinement.build["ocp_build"] == "virtual machine"
    assert planner.wait_until_compiled(COMPILE_WAIT_S)
    again = planner.last
    assert again is not first and again.ok and not planner.compiling
    assert again.pipeline.refinement.build["ocp_build"] == "loaded"
    assert again.pipeline.refinement.build["ocp_shape_solver"] == "fatrop"
    assert planner.wait_until_compiled(0.0)  # nothing left to wait for
    moved = planner.replan(np.asarray(planner.scene.motion.control_points_m[-1]) + [0.01, 0.0, 0.0])
    assert moved.ok and moved.verification.passed
    assert moved.pipeline.refinement.history[0]["start"] == "previous plan"
    assert moved.pipeline.refinement.build["ocp_shape_solver"] == "fatrop"


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler")
def test_a_replan_that_needs_a_new_shape_does_not_wait_for_its_compile(tmp_path, monkeypatch):
    """A moved goal whose path needs velocity rows of more joints is another shape. The re-plan
    waits for its compile no longer than a run does (SLOSHPLAN_COMPILE_WAIT_S): it solves on the
    virtual machine while gcc goes on (`compiling`), and once the library is in, the re-plans
    load it. Here the joints' implied-speed ratio at 0 stands in for a goal that needs more joints,
    and a wait of 0 s for a compile longer than the wait."""
    from sloshplan import jit
    from sloshplan.stages import refine

    scene, _ = _compiled_small(SMALL_ROBOT, tmp_path, monkeypatch)
    planner = Planner.from_scene(scene)
    first = planner.plan()
    assert first.ok and not planner.compiling and first.pipeline.refinement.build["ocp_build"] == "compiled"
    joints = first.pipeline.refinement.build["ocp_joint_rows"]

    monkeypatch.setenv(jit.COMPILE_WAIT_ENV, "0")  # a run would not wait for this compile (a plan does)
    monkeypatch.setattr(refine, "IMPLIED_JOINT_RATIO", 0.0)
    goal = np.asarray(planner.scene.motion.control_points_m[-1]) + [0.01, 0.0, 0.0]
    moved = planner.replan(goal)
    build = moved.pipeline.refinement.build
    assert moved.ok and moved.verification.passed and planner.compiling
    assert build["ocp_virtual_machine"] and build["ocp_jit_reason"] in jit.DEFERRED_REASONS
    assert set(build["ocp_joint_rows"]) > set(joints)  # another shape
    assert moved.pipeline.refinement.history[0]["start"] == "previous plan"

    assert planner.wait_until_compiled(COMPILE_WAIT_S)
    again = planner.replan(goal + [0.0, 0.01, 0.0])
    build = again.pipeline.refinement.build
    assert again.ok and again.verification.passed and not planner.compiling
    assert not build["ocp_virtual_machine"] and build["ocp_build"] in ("loaded", "in memory")
    assert set(build["ocp_joint_rows"]) > set(joints)


def test_a_problem_kept_in_memory_on_the_virtual_machine_still_counts_as_compiling():
    """A re-plan that finds the shape's virtual-machine problem in memory (its compile still in the
    background) planned while compiling, as the run that built it did."""
    from types import SimpleNamespace

    from sloshplan.pipeline.run import planned_while_compiling

    def pipe(build):
        return SimpleNamespace(refinement=SimpleNamespace(build=build))

    kept = {"ocp_build": "in memory", "ocp_virtual_machine": True, "ocp_jit_reason": "second"}
    assert planned_while_compiling(pipe(kept))
    assert not planned_while_compiling(pipe({**kept, "ocp_jit_reason": "memory"}))  # no compile to come
    assert not planned_while_compiling(pipe({**kept, "ocp_virtual_machine": False, "ocp_jit_reason": None}))


def test_a_plan_made_while_its_problem_compiles_sets_up_no_replan_solver(planner_and_first, monkeypatch):
    """Setting the re-plan solver up needs the library: while it compiles in the background that
    would block `plan()` until the compile ends (about 45 s on matrix_arc); `wait_until_compiled`
    does that when asked."""
    from types import SimpleNamespace

    from sloshplan.pipeline import planner as planner_mod

    planner, first = planner_and_first
    setups = []
    monkeypatch.setattr(planner_mod.Planner, "_prepare_replan", staticmethod(lambda result: setups.append(result)))
    for reason, expected in (("wait", 0), (None, 1)):
        build = {"ocp_build": "virtual machine" if reason else "loaded", "ocp_virtual_machine": bool(reason),
                 "ocp_jit_reason": reason}
        pipe = SimpleNamespace(ok=True, error=None, refinement=SimpleNamespace(build=build))
        fake = planner_mod.PlanResult(pipe, 1.0)
        monkeypatch.setattr(planner, "_run", lambda scene, warm, fake=fake: fake)
        setups.clear()
        assert planner.plan() is fake
        assert len(setups) == expected


P2P_SAME_T_END_REL = 1e-6
"""A point-to-point re-plan from the previous optimum runs the rounds a plan from the spline plan
runs (the same first margin, the same tightening) and ends at the same optimum, both to IPOPT's
tolerance (measured on this scene, 1-30 cm moves: equal to 5 decimals)."""


@pytest.fixture(scope="module")
def p2p_planner(tmp_path_factory):
    """A planner for a free-tray point-to-point scene (motion.optimize_path), its first plan made."""
    from test_p2p_pipeline import BASE

    path = tmp_path_factory.mktemp("p2p") / "p2p.yaml"
    path.write_text(yaml.safe_dump(BASE))
    planner = Planner.from_scene(path)
    first = planner.plan()
    assert first.ok and first.pipeline.planner["kept"] == "point-to-point"
    return planner, first


def test_a_point_to_point_replan_starts_from_the_previous_optimum_and_ends_where_a_fresh_plan_ends(p2p_planner):
    """The point-to-point OCP re-plans from the last plan's optimum and multipliers: it ends at the
    plan `run` makes of the moved scene, in fewer iterations; the result reports that plan (the
    point-to-point motion, not the spline plan it was started from)."""
    planner, first = p2p_planner
    assert first.t_end_s == pytest.approx(first.pipeline.p2p.motion.t_end_s)
    assert first.t_end_s < first.pipeline.refinement.law.t_end_s  # the spline plan is the longer
    goal = np.asarray(planner.scene.motion.points_m[-1]) + [0.02, 0.01, 0.0]
    moved = planner.replan(goal)
    assert moved.ok and moved.verification.passed and moved.pipeline.planner["kept"] == "point-to-point"
    warm = moved.pipeline.p2p.history
    assert warm[0].start == "previous plan"
    fresh = run(moved_goal(first.scene, goal), baselines=False)
    assert fresh.ok and fresh.p2p.history[0].start == "start motion"
    assert moved.t_end_s == pytest.approx(fresh.t_end_s, rel=P2P_SAME_T_END_REL)
    assert sum(r.iterations for r in warm) < sum(r.iterations for r in fresh.p2p.history)
    p2p_solve = sum(r.solve_time_s for r in warm)
    assert moved.solve_time_s == pytest.approx(moved.pipeline.refinement.solve_time_s + p2p_solve)


def test_a_point_to_point_replan_whose_start_is_lost_plans_from_the_spline_plan(p2p_planner, monkeypatch):
    """Past P2P_REPLAN_MAX_ITERATIONS (here 1) the previous optimum is no start: the moved scene's
    point-to-point OCP starts from its spline plan, as in a first plan; the same for a warm start
    of another layout."""
    from dataclasses import replace

    from sloshplan.stages import p2p
    from sloshplan.stages.ocp.solvers import Optimum

    planner, _ = p2p_planner
    goal = np.asarray(planner.scene.motion.points_m[-1]) + [0.0, 0.01, 0.0]
    monkeypatch.setattr(p2p, "P2P_REPLAN_MAX_ITERATIONS", 1)
    moved = planner.replan(goal)
    assert moved.ok and moved.pipeline.p2p.history[0].start == "start motion"
    monkeypatch.undo()
    last = planner.last.pipeline
    other = replace(last.p2p_warm, optimum=Optimum(np.zeros(3)))
    again = run(last.scene, baselines=False, warm=last.refinement.warm, p2p_warm=other)
    assert again.ok and again.p2p.history[0].start == "start motion"


@pytest.mark.slow
def test_a_replan_depends_on_its_goal_not_on_the_plans_before_it(tmp_path):
    """A scene whose plans tighten their limit (Trajectory 2 at N = 60: three rounds, NL at 0.88
    of the limit): each re-plan runs the rounds of a plan from scratch, from the first margin, so
    a planner walked back to its first goal plans the first plan again. (Starting at the last
    plan's tightened scale let it only shrink along the walk.)"""
    from sloshplan.stages.slosh_ocp import OCP_LIMIT_MARGIN

    data = yaml.safe_load((SEMICIRCLE.parent / "trajectory_2_4.yaml").read_text())
    data["optimizer"]["n_intervals"] = 60
    scene = tmp_path / "t24.yaml"
    scene.write_text(yaml.safe_dump(data))
    planner = Planner.from_scene(scene)
    first = planner.plan()
    assert first.ok and first.pipeline.refinement.history[-1]["eta_scale"] < OCP_LIMIT_MARGIN  # it tightened
    g0 = np.asarray(planner.scene.motion.control_points_m[-1])
    for move in ([0.02, 0.0, 0.0], [0.0, 0.03, 0.0]):
        assert planner.replan(g0 + move).ok
    back = planner.replan(g0)
    assert back.ok and back.pipeline.refinement.history[0]["start"] == "previous plan"
    assert back.pipeline.refinement.history[0]["eta_scale"] == OCP_LIMIT_MARGIN
    assert back.t_end_s == pytest.approx(first.t_end_s, rel=SAME_T_END_REL)
