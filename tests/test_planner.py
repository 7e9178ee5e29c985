"""`sloshplan.Planner`: plan a scene, re-plan it as its goal moves (issue 10)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sloshplan import Planner
from sloshplan.errors import SceneError
from sloshplan.pipeline.planner import moved_goal
from sloshplan.pipeline.run import run

SMALL_ROBOT = Path(__file__).resolve().parent / "pipeline_scenes" / "small_robot.yaml"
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
    out = moved.export(tmp_path / "moved")
    assert (out / "report.json").exists() and (out / "joints.csv").exists()


def test_a_bad_goal_is_bad_input(planner_and_first):
    planner, _ = planner_and_first
    with pytest.raises(SceneError, match="goal_m"):
        planner.replan([0.1, 0.2])
    with pytest.raises(SceneError, match="goal_m"):
        planner.replan([0.1, np.nan, 0.3])


def test_an_unreachable_goal_is_reported_like_run(planner_and_first):
    planner, _ = planner_and_first
    before = planner.scene
    result = planner.replan([5.0, 5.0, 5.0])
    assert not result.ok and result.error.exit_code == 3
    assert planner.scene is before  # a failed re-plan keeps the last scene
