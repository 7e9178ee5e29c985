"""Point-to-point as a scene mode (motion.optimize_path): the scene keys and their errors, the
pipeline keeping the shorter verified plan, and its export checked again from the files."""

from __future__ import annotations

import copy
from pathlib import Path
import json

import numpy as np
import pytest

from sloshplan.errors import SceneError
from sloshplan.pipeline.run import plan_and_export
from sloshplan.pipeline.scene import parse_scene
from sloshplan.stages import slosh
from sloshplan.stages.artifacts import SloshLimits, TrayLayout
from sloshplan.stages.motion import read_motion_csv
from sloshplan.stages.p2p import bang_bang_time_s
from sloshplan.stages.verify import verify

RESAMPLED_REL = 1e-3  # the exported 500 Hz samples re-splined vs the planned motion's peak

BASE = {
    "name": "p2p-small",
    "tray": {"row": {"count": 2, "pitch_m": 0.12}},
    "container": {"radius_m": 0.049, "fill_height_m": 0.08},
    "motion": {"kind": "volumes", "points_m": [[0.0, 0.0, 1.2], [0.25, 0.15, 1.3], [0.5, 0.0, 1.2]],
               "volume_radius_m": 0.05, "theta_rad": [0.0, 1.0], "optimize_path": True},
    "slosh": {"eta_limit_m": 0.015},
    "optimizer": {"model": "NL", "n_intervals": 30},
    "export": {"plots": False},
}


def scene_dict(**motion):
    raw = copy.deepcopy(BASE)
    raw["motion"].update(motion)
    return {k: v for k, v in raw.items()}


def motion_without(raw, *keys):
    for k in keys:
        raw["motion"].pop(k, None)
    return raw


@pytest.mark.parametrize("change, key", [
    (dict(kind="path", control_points_m=[[0, 0, 1.2], [0.5, 0, 1.2]], points_m=None, volume_radius_m=None),
     "motion.optimize_path"),
    (dict(volume_radius_m=0.32), "motion.points_m[1]"),  # the ball holds the start point
    (dict(volume_radius_m=None, volume_half_extents_m=[[0.3, 0.2, 0.2]]), "motion.points_m[1]"),
    (dict(volume_radius_m=None, volume_radii_m=[0.05, 0.05]), "motion.volume_radii_m"),
    (dict(volume_radii_m=[0.05]), "motion.volume_radii_m"),  # two ways at once
    (dict(z_min_m=1.25), "motion.points_m[0]"),
    (dict(z_min_m=1.3, z_max_m=1.1), "motion.z_max_m"),
])
def test_bad_point_to_point_keys_name_the_key(change, key):
    raw = scene_dict(**change)
    raw["motion"] = {k: v for k, v in raw["motion"].items() if v is not None}
    with pytest.raises(SceneError) as err:
        parse_scene(raw)
    assert err.value.details.get("key") == key or str(err.value).startswith(key), str(err.value)


def test_z_band_needs_optimize_path():
    with pytest.raises(SceneError, match="motion.z_min_m"):
        parse_scene(scene_dict(optimize_path=False, z_min_m=1.0))


def test_boxes_and_radii_parse_to_volumes():
    boxes = parse_scene(motion_without(scene_dict(volume_half_extents_m=[[0.05, 0.04, 0.03]]), "volume_radius_m"))
    assert boxes.motion.volume_boxes_or_balls() == [([0.25, 0.15, 1.3], [0.05, 0.04, 0.03])]
    radii = parse_scene(motion_without(scene_dict(volume_radii_m=[0.07]), "volume_radius_m"))
    assert radii.motion.volume_boxes_or_balls() == [([0.25, 0.15, 1.3], 0.07)]


def test_free_tray_plan_is_optimized_kept_and_exported(tmp_path):
    """Through a 5 cm box: the point-to-point plan is kept, shorter than the spline plan, passes
    its leg end inside the box, and the exported tray.csv re-checked with NL meets the limit."""
    import yaml

    raw = motion_without(scene_dict(volume_half_extents_m=[[0.05, 0.05, 0.05]]), "volume_radius_m")
    path = tmp_path / "scene.yaml"
    path.write_text(yaml.safe_dump(raw))
    res = plan_and_export(path, tmp_path / "out")
    assert res.ok, res.error
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    planner = report["planner"]
    assert planner["kept"] == "point-to-point", planner["why"]
    assert report["t_end_s"] == pytest.approx(planner["p2p_t_end_s"]) == pytest.approx(res.t_end_s)
    assert planner["p2p_t_end_s"] < planner["spline_t_end_s"]
    assert report["verify"]["passed"]
    end_leg = res.p2p.motion.state(res.p2p.motion.waypoint_times_s()[:1]).r_m[0]
    assert np.all(np.abs(end_leg - np.array([0.25, 0.15, 1.3])) <= 0.05 * (1 + 1e-6))
    exported = read_motion_csv(tmp_path / "out" / "tray.csv")
    assert exported.t_end_s == pytest.approx(res.p2p.motion.t_end_s, abs=1e-9)
    c = slosh.container_constants(0.049, 0.08)
    ver = verify(exported, TrayLayout.row(2, 0.12), c, SloshLimits(0.015), model="NL")
    assert ver.eta_max_m <= 0.015 * (1 + RESAMPLED_REL)
    assert {"/path/optimized", "/volumes"} <= set(report["export"]["mcap_messages"])


def test_joint_rate_rows_bound_the_mapped_rate():
    """A one-'joint' map qd = rd_x / v_max on the straight 0.2 m move: the OCP's peak x speed
    drops to v_max (at the nodes and, for this constant-jerk motion, between them) and the
    move takes longer than under the jerk bound alone."""
    from sloshplan.stages.p2p import PointToPointOptions, build_point_to_point, node_times, solve_point_to_point
    from test_p2p import straight_start

    tray, c = TrayLayout.row(1, 0.09), slosh.container_constants(0.035, 0.040)
    points = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.2, 0.0, 0.0]])
    free = PointToPointOptions(model="L", verify_model="L", n_per_phase=20, lift_ratio_min=None)
    prob = build_point_to_point(points, (0.0, 0.0), tray, c, SloshLimits(1.0), free)
    unbounded, _ = solve_point_to_point(prob, straight_start())
    v_peak = float(np.max(unbounded.state(np.linspace(0, unbounded.t_end_s, 2001)).rd_m_s[:, 0]))
    v_max = 0.6 * v_peak
    prob1 = build_point_to_point(points, (0.0, 0.0), tray, c, SloshLimits(1.0), free, n_joint_rows=1)
    A = np.zeros((prob1.n_intervals + 1, 1, 12))
    A[:, 0, 3] = 1.0 / v_max  # the rd_x column of [r, rd, rdd, theta, thd, thdd]
    bounded, _ = solve_point_to_point(prob1, straight_start(), joint_rows=(A, np.zeros((prob1.n_intervals + 1, 1))))
    fine = bounded.state(np.linspace(0, bounded.t_end_s, 4001)).rd_m_s[:, 0]
    assert np.max(np.abs(bounded.state(bounded.t_nodes_s).rd_m_s[:, 0])) <= v_max * (1 + 1e-6)
    assert np.max(np.abs(fine)) <= v_max * (1 + 1e-3)
    assert bounded.t_end_s > unbounded.t_end_s * 1.05
    assert node_times(prob1, bounded).size == prob1.n_intervals + 1
    with pytest.raises(ValueError, match="joint_rows"):
        solve_point_to_point(prob1, straight_start())


def small_robot_waypoints(tmp_path: Path, **robot: object) -> Path:
    """The small Comau scene's path as three waypoints with optimize_path (N = 30, no plots), the
    robot's keys updated by `robot`; written to tmp_path."""
    import yaml

    raw = yaml.safe_load((Path(__file__).parent / "pipeline_scenes" / "small_robot.yaml").read_text())
    ctrl = np.asarray(raw["motion"]["control_points_m"])
    raw["motion"] = {"kind": "waypoints", "points_m": [ctrl[0].tolist(), ctrl[2].tolist(), ctrl[4].tolist()],
                     "theta_rad": raw["motion"]["theta_rad"], "optimize_path": True}
    raw["robot"].update(robot)
    raw["optimizer"]["n_intervals"] = 30
    raw["export"]["plots"] = False
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


@pytest.mark.slow
def test_robot_plan_is_optimized_within_the_joint_limits(tmp_path):
    """The small Comau scene's path as three waypoints: the point-to-point plan is kept only if its
    500 Hz joint re-check passes; either way the exported plan passes it and names what it kept."""
    res = plan_and_export(small_robot_waypoints(tmp_path), tmp_path / "out")
    assert res.ok, res.error
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["planner"]["kept"] == "point-to-point", report["planner"]["why"]
    assert report["t_end_s"] < report["planner"]["spline_t_end_s"]
    assert max(report["export"]["joint_peaks"]["qd_ratio_max"]) <= 1.0 + 1e-6
    assert report["planner"]["joints"]["sigma_min"] >= 1e-2


ROBOT_QDD_MAX_RAD_S2 = 12.0
"""A joint acceleration limit below the ~17 rad/s^2 the small robot's point-to-point plan reaches
without it (so the acceleration rows must bind)."""


@pytest.mark.slow
def test_robot_plan_holds_a_binding_joint_acceleration_limit(tmp_path):
    """Joint acceleration limits on every joint (eq. 5.7k): the point-to-point plan is kept, the
    export's 500 Hz re-check finds every joint within its acceleration limit, and the rounds
    re-linearized the rows because the first, linearized plan broke it."""
    limits = {f"joint_{j}": {"has_acceleration_limits": True, "max_acceleration": ROBOT_QDD_MAX_RAD_S2}
              for j in range(1, 7)}
    res = plan_and_export(small_robot_waypoints(tmp_path, joint_limits=limits), tmp_path / "out")
    assert res.ok, res.error
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    planner = report["planner"]
    assert planner["kept"] == "point-to-point", planner["why"]
    peaks = report["export"]["joint_peaks"]
    assert max(peaks["qdd_ratio_max"]) <= 1.0 + 1e-6 and max(peaks["qd_ratio_max"]) <= 1.0 + 1e-6
    rows = [h["second_row"] for h in planner["p2p_history"]]
    assert "joint acceleration ratio" in rows
    assert any(h["event"] == "tighten joints" for h in planner["p2p_history"])


def test_joint_checks_tighten_only_the_kind_over_its_limit():
    from sloshplan.stages.p2p import JOINT_SAFETY, JointRowCheck

    check = JointRowCheck((0.8, 1.25, 0.5), ("position", "velocity", "acceleration"), None, (1.0, 0.9, 1.0))
    assert not check.passed and check.worst_ratio == 1.25 and check.worst_row == "joint velocity ratio"
    assert check.tightened() == pytest.approx((1.0, 0.9 * JOINT_SAFETY / 1.25, 1.0))
    assert JointRowCheck((0.99, 1.0), ("a", "b"), None, (1.0, 1.0)).passed


def test_a_waypoint_out_of_reach_names_its_index(tmp_path):
    """A robot scene whose second waypoint is 3 m away: exit 3 naming motion.points_m[1], only
    report.json written."""
    import yaml

    raw = yaml.safe_load((Path(__file__).parent / "pipeline_scenes" / "small_robot.yaml").read_text())
    ctrl = np.asarray(raw["motion"]["control_points_m"])
    raw["motion"] = {"kind": "waypoints", "points_m": [ctrl[0].tolist(), [3.0, 0.0, 1.2], ctrl[4].tolist()],
                     "theta_rad": raw["motion"]["theta_rad"], "optimize_path": True}
    path = tmp_path / "far.yaml"
    path.write_text(yaml.safe_dump(raw))
    res = plan_and_export(path, tmp_path / "out")
    assert res.error is not None and res.error.exit_code == 3
    assert "motion.points_m[1]" in res.error.one_line()
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["report.json"]


def test_compiled_nlp_is_keyed_by_shape_and_gives_the_plan_of_the_virtual_machine(tmp_path, monkeypatch):
    """optimizer.jit on: the NLP compiled to C gives the plan of CasADi's virtual machine, and a
    second problem of the same shape (other waypoints, a sphere instead of a point, other
    containers and limits) in a new process loads that library instead of compiling one."""
    import shutil
    from dataclasses import replace

    from sloshplan.stages import p2p
    from test_p2p import straight_start

    if shutil.which("gcc") is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    p2p.clear_compiled()
    tray, c = TrayLayout.row(1, 0.09), slosh.container_constants(0.035, 0.040)
    points = np.array([[0.0, 0.0, 0.0], [0.1, 0.02, 0.0], [0.2, 0.0, 0.0]])
    opts = p2p.PointToPointOptions(model="L", verify_model="L", n_per_phase=6, jit="on")
    compiled = p2p.build_point_to_point(points, (0.0, 0.5), tray, c, SloshLimits(0.005), opts)
    assert compiled.build_diagnostics["compiled"] and not compiled.build_diagnostics["jit_cache_hit"]
    vm = p2p.build_point_to_point(points, (0.0, 0.5), tray, c, SloshLimits(0.005), replace(opts, jit="off"))
    plans = [p2p.solve_point_to_point(prob, straight_start())[0] for prob in (vm, compiled)]
    assert plans[1].t_end_s == pytest.approx(plans[0].t_end_s, rel=1e-6)
    np.testing.assert_allclose(plans[1].kin_nodes, plans[0].kin_nodes, atol=1e-6)
    p2p.clear_compiled()  # as a new process would start
    other = p2p.build_point_to_point(points * 1.2 + [0.0, 0.0, 0.3], (0.2, -0.4), TrayLayout.row(1, 0.12),
                                     slosh.container_constants(0.045, 0.05), SloshLimits(0.008), opts,
                                     volume_radii_m=[0.01])
    assert other.shape == compiled.shape
    assert other.build_diagnostics["jit_cache_hit"] and not other.build_diagnostics["compiled"]
    moved, _ = p2p.solve_point_to_point(other, straight_start(0.24))
    assert moved.t_end_s != pytest.approx(plans[1].t_end_s, rel=1e-3)
    p2p.clear_compiled()


def test_a_problem_solved_on_the_virtual_machine_while_compiling_loads_the_library_once_there(tmp_path,
                                                                                              monkeypatch):
    """With runs that wait for no compile, the first problem of a shape is built on the virtual
    machine while its compile runs in the background; a later problem of the shape in the same
    process loads the library once it is in place, not the fallback kept in memory."""
    import shutil
    import time

    from sloshplan import jit
    from sloshplan.stages import p2p

    if shutil.which("gcc") is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv(jit.COMPILE_WAIT_ENV, "0")
    p2p.clear_compiled()
    tray, c = TrayLayout.row(1, 0.09), slosh.container_constants(0.035, 0.040)
    points = np.array([[0.0, 0.0, 0.0], [0.1, 0.02, 0.0], [0.2, 0.0, 0.0]])
    opts = p2p.PointToPointOptions(model="L", verify_model="L", n_per_phase=7, jit="on")
    try:
        first = p2p.build_point_to_point(points, (0.0, 0.5), tray, c, SloshLimits(0.005), opts)
        assert first.build_diagnostics["virtual_machine"] and jit.COMPILE_WAIT_ENV in first.build_diagnostics["jit_error"]
        assert first.build_diagnostics["jit_reason"] == "wait"
        deadline = time.monotonic() + 240.0
        while time.monotonic() < deadline and (not list(tmp_path.glob("sloshplan_p2p_ipopt_*.so"))
                                               or list(tmp_path.glob("build-*"))):
            time.sleep(0.2)
        second = p2p.build_point_to_point(points, (0.0, 0.4), tray, c, SloshLimits(0.005), opts)
    finally:
        p2p.clear_compiled()
    assert second.build_diagnostics["jit_cache_hit"] and not second.build_diagnostics.get("virtual_machine")
    assert not second.build_diagnostics["in_memory"]


def test_hermite_simpson_and_rk4_give_the_same_plan_on_a_fine_grid():
    """Both transcriptions of the point-to-point OCP converge to the same optimum as the grid
    refines (the straight move with a turning tray, sloshing binding): within 1 % at 20 intervals
    per leg, and the Hermite-Simpson plan passes the continuous check."""
    from sloshplan.stages.p2p import PointToPointOptions, plan_point_to_point
    from test_p2p import straight_start

    tray, c = TrayLayout.row(2, 0.09), slosh.container_constants(0.035, 0.040)
    points = np.array([[0.0, 0.0, 0.0], [0.1, 0.02, 0.0], [0.2, 0.0, 0.0]])
    res = {tr: plan_point_to_point(points, (0.0, 0.5), tray, c, SloshLimits(0.004),
                                   PointToPointOptions(model="NL", n_per_phase=20, transcription=tr),
                                   start=straight_start())
           for tr in ("hermite-simpson", "rk4")}
    hs, rk4 = res["hermite-simpson"], res["rk4"]
    assert hs.verification.passed and rk4.verification.passed
    assert hs.motion.diagnostics["transcription"] == "hermite-simpson"
    assert hs.motion.t_end_s == pytest.approx(rk4.motion.t_end_s, rel=0.01)
    assert hs.motion.t_end_s > 1.05 * bang_bang_time_s(0.2, 200.0)  # the sloshing limit binds
