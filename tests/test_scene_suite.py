"""Robustness suite: every scene in tests/scenes runs scene -> path -> joints -> timing and either
succeeds or fails with exactly the error class (and key) that tests/scenes/expected.yaml names."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from sloshplan.errors import SloshplanError
from sloshplan.pipeline.scene import load_scene
from sloshplan.robot import load_robot
from sloshplan.stages.joints import follow_path
from sloshplan.stages.path import build_path
from sloshplan.stages.timing import time_optimal

SCENES = Path(__file__).resolve().parent / "scenes"
EXPECTED = yaml.safe_load((SCENES / "expected.yaml").read_text())
#: A planned law must end at rest on s = 1.
END_TOL = 1e-9


def plan(path: Path):
    """The first four stages, as the pipeline runs them."""
    scene = load_scene(path)
    gpath = build_path(scene.motion_spec())
    rpath = None
    if scene.robot is not None:
        robot = load_robot(**scene.robot.load_kwargs(base_dir=path.parent))
        rpath = follow_path(gpath, robot, q_seed_rad=scene.robot.q_seed_rad, n_samples=scene.motion.path_samples)
    law = time_optimal(gpath, rpath, scene.timing_limits(), n_gridpoints=scene.motion.path_samples - 1)
    return scene, gpath, rpath, law


def test_every_expectation_has_a_scene():
    files = {p.name for p in SCENES.glob("*.yaml")} - {"expected.yaml"}
    assert set(EXPECTED) <= files


def test_unlisted_scenes_run_or_fail_cleanly():
    unlisted = sorted({p.name for p in SCENES.glob("*.yaml")} - {"expected.yaml"} - set(EXPECTED))
    for name in unlisted:  # scenes others drop here: any outcome but a bare exception
        try:
            plan(SCENES / name)
        except SloshplanError as err:
            assert "\n" not in err.one_line(), name


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_scene(name):
    want = EXPECTED[name]
    want = want if isinstance(want, dict) else {"outcome": want}
    if want["outcome"] == "ok":
        scene, gpath, rpath, law = plan(SCENES / name)
        assert law.t_end_s > 0 and np.isfinite(law.t_end_s)
        assert law.evaluate(law.t_end_s) == pytest.approx(1.0, abs=END_TOL)
        assert abs(float(law.evaluate(law.t_end_s, 1))) <= END_TOL
        if rpath is not None:
            assert np.all(rpath.q_rad >= rpath.q_min_rad - 1e-9) and np.all(rpath.q_rad <= rpath.q_max_rad + 1e-9)
        if "t_end_s" in want:  # [min, max]
            lo, hi = want["t_end_s"]
            assert lo <= law.t_end_s <= hi
        return
    with pytest.raises(SloshplanError) as info:
        plan(SCENES / name)
    err = info.value
    assert type(err).__name__ == want["outcome"], err.one_line()
    assert "\n" not in err.one_line()
    if "key" in want:
        assert err.key == want["key"]
    if "joint" in want:
        assert err.joint == want["joint"]
