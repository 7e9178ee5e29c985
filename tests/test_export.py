"""Read back every export of a fabricated, verified plan (stages/export.py, export_mcap.py, plots.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import yaml

from export_fixtures import JOINTS, make_plan, make_robot_path
from sloshplan.errors import SceneError, VerificationError
from sloshplan.stages import export as export_mod
from sloshplan.stages.export import ExportOptions, export_plan, time_grid
from sloshplan.stages.export_mcap import eta_indices, read_counts

PATH_TOL_M = 1e-9
"""tray.csv rows equal r(s(t)) to this (12 significant digits on ~1 m)."""
JOINT_TOL_RAD = 1e-9
"""Controller and CSV joints equal q(s(t)) to this (10+ significant digits)."""
NS_TOL = 1
"""time_from_start and MCAP log times agree with t to the nanosecond."""

NO_FILES = ExportOptions(plots=False, mcap=False)


def _load_yaml(path):
    """A YAML file through libyaml's safe loader when present (same grammar, 10x faster)."""
    return yaml.load(path.read_text(), Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))


def _csv(path):
    lines = path.read_text().splitlines()
    return lines[0].split(","), np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)


def _q_exact(plan, t):
    s = np.clip(plan.law.evaluate(t, 0), 0, 1)
    return np.asarray(plan.robot_path.q_at(s))


def test_time_grid_ends_exactly_at_t_end():
    t = time_grid(1.2345, 500.0)
    assert t[0] == 0.0 and t[-1] == 1.2345
    assert np.all(np.diff(t) > 0)
    assert np.allclose(np.diff(t)[:-1], 1 / 500.0, rtol=0, atol=1e-12)
    assert t.size == math.ceil(1.2345 * 500) + 1
    # A duration on the grid adds no extra sample.
    assert time_grid(1.2, 500.0).size == 601


def test_tray_and_joint_csv(tmp_path):
    plan = make_plan(options=NO_FILES)
    export_plan(tmp_path / "o", plan)
    header, tray = _csv(tmp_path / "o" / "tray.csv")
    assert header == ["t_s", "x_m", "y_m", "z_m", "theta_rad"]
    t = tray[:, 0]
    assert t[0] == 0.0 and t[-1] == plan.law.t_end_s  # exactly, not approximately
    assert np.all(np.diff(t) > 0)
    st = plan.motion.state(t)
    assert np.max(np.abs(tray[:, 1:4] - st.r_m)) < PATH_TOL_M
    assert np.max(np.abs(tray[:, 4] - st.theta_rad)) < PATH_TOL_M
    assert np.allclose(tray[-1, 1:4], plan.path.position_m(1.0), atol=PATH_TOL_M)

    jheader, joints = _csv(tmp_path / "o" / "joints.csv")
    assert jheader == ["t_s", *JOINTS]
    assert np.array_equal(joints[:, 0], t)
    assert np.max(np.abs(joints[:, 1:] - _q_exact(plan, t))) < JOINT_TOL_RAD


@pytest.mark.parametrize("t_end_s", [1.2345, 1.2])
def test_controller_file_rows_hold_and_units(tmp_path, t_end_s):
    opts = ExportOptions(plots=False, mcap=False, rate_hz=500.0, hold_s=1.0)
    plan = make_plan(options=opts, t_end_s=t_end_s)
    m = export_plan(tmp_path / "o", plan)
    path = tmp_path / "o" / "controller" / "fab-scene_joints.txt"
    text = path.read_text().splitlines()
    assert all(len(line.split(";")) == 6 for line in text)  # 6 columns, ';', no header
    rows = np.loadtxt(path, delimiter=";")
    assert rows.shape[0] == math.ceil(opts.rate_hz * (opts.hold_s + t_end_s) - 1e-9) + 1
    assert m.rows["controller/fab-scene_joints.txt"] == rows.shape[0]
    q0 = _q_exact(plan, np.array([0.0]))[0]
    assert np.allclose(rows[:500], q0, atol=JOINT_TOL_RAD)  # hold of the start pose
    t = np.arange(rows.shape[0] - 500) / opts.rate_hz  # the motion at the controller's fixed rate
    assert np.max(np.abs(rows[500:] - _q_exact(plan, t))) < JOINT_TOL_RAD
    assert np.allclose(rows[-1], _q_exact(plan, np.array([t_end_s]))[0], atol=JOINT_TOL_RAD)


def test_controller_degrees_and_offsets(tmp_path):
    offsets = (0.6, 0.0, 0.0, 0.0, 0.0, -0.1)
    opts = ExportOptions(plots=False, mcap=False, controller_units="deg", hold_s=0.5, rate_hz=250.0,
                         joint_offsets_rad=offsets)
    plan = make_plan(options=opts)
    export_plan(tmp_path / "o", plan)
    rows = np.loadtxt(tmp_path / "o" / "controller" / "fab-scene_joints.txt", delimiter=";")
    assert rows.shape[0] == math.ceil(250.0 * (0.5 + plan.law.t_end_s)) + 1
    q0 = _q_exact(plan, np.array([0.0]))[0]
    assert np.allclose(rows[0], np.degrees(q0 + np.array(offsets)), atol=1e-7)
    # joints.csv stays in the URDF convention (no offsets, rad).
    _, joints = _csv(tmp_path / "o" / "joints.csv")
    assert np.allclose(joints[0, 1:], q0, atol=JOINT_TOL_RAD)


def test_joint_trajectory_yaml(tmp_path):
    plan = make_plan(options=NO_FILES)
    export_plan(tmp_path / "o", plan)
    doc = _load_yaml(tmp_path / "o" / "controller" / "joint_trajectory.yaml")
    assert doc["joint_names"] == list(JOINTS)
    pts = doc["points"]
    ns = np.array([p["time_from_start"]["sec"] * 10**9 + p["time_from_start"]["nanosec"] for p in pts])
    assert ns[0] == 0 and np.all(np.diff(ns) > 0)
    assert all(0 <= p["time_from_start"]["nanosec"] < 10**9 for p in pts)
    assert abs(ns[-1] - plan.law.t_end_s * 1e9) <= NS_TOL
    q = np.array([p["positions"] for p in pts])
    qd = np.array([p["velocities"] for p in pts])
    qdd = np.array([p["accelerations"] for p in pts])
    rp = plan.robot_path
    assert np.all(q >= rp.q_min_rad) and np.all(q <= rp.q_max_rad)
    assert np.all(np.abs(qd) <= rp.qd_max_rad_s) and np.all(np.abs(qdd) <= rp.qdd_max_rad_s2)
    # Closed form: q(s) = q0 + s dq, so qd = dq sd and qdd = dq sdd.
    t = ns / 1e9
    dq = rp.dq_ds_rad[0]
    assert np.allclose(qd, np.outer(plan.law.evaluate(t, 1), dq), atol=1e-9)
    assert np.allclose(qdd, np.outer(plan.law.evaluate(t, 2), dq), atol=1e-7)
    assert np.max(np.abs(qd)) > 0.1  # it moves


def test_report_json(tmp_path):
    plan = make_plan(options=NO_FILES)
    export_plan(tmp_path / "o", plan)
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    assert rep["t_end_s"] == plan.law.t_end_s and rep["solve_time_s"] == 0.2
    assert rep["stages"]["refine"] == {"wall_s": 0.2, "status": "ok", "diagnostics": {"iterations": 12}}
    v = rep["verify"]
    assert v["model"] == "NL" and v["passed"] is True and v["eta_limit_m"] == 0.015
    assert [c["index"] for c in v["containers"]] == [0, 1, 2]
    assert v["containers"][0]["offset_m"] == [-0.09, 0.0]
    assert {"eta_max_m", "eta_residual_max_m"} <= set(v["containers"][0])
    assert rep["export"]["rows"]["tray.csv"] == math.ceil(plan.law.t_end_s * 500) + 1
    assert max(rep["export"]["joint_peaks"]["qd_ratio_max"]) <= 1.0


def test_mcap_topics_counts_and_crc(tmp_path):
    plan = make_plan(options=ExportOptions(plots=False))
    m = export_plan(tmp_path / "o", plan)
    f = tmp_path / "o" / "run.mcap"
    n = math.ceil(plan.law.t_end_s * 500) + 1
    want = {"/tray/pose": n, "/tf": n, "/joint_states": n, "/slosh/eta": plan.verification.t_s.size,
            "/path": 1, "/tray/containers": 1, "/log": len(plan.stages) + 1}
    assert read_counts(f) == want
    assert dict(m.mcap_messages) == want

    from mcap.reader import make_reader

    with open(f, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        schemas = {c.topic: reader.get_summary().schemas[c.schema_id].name
                   for c in reader.get_summary().channels.values()}
        poses = [(msg.log_time, json.loads(msg.data)) for _, _, msg in reader.iter_messages(topics=["/tray/pose"])]
    assert schemas["/tray/pose"] == "foxglove.PoseInFrame" and schemas["/tf"] == "foxglove.FrameTransform"
    assert schemas["/log"] == "foxglove.Log" and schemas["/path"] == "foxglove.SceneUpdate"
    # log time = start time + trajectory time
    assert poses[0][0] == plan.start_time_ns
    assert abs(poses[-1][0] - (plan.start_time_ns + plan.law.t_end_s * 1e9)) <= NS_TOL
    last = poses[-1][1]["pose"]["position"]
    assert np.allclose([last["x"], last["y"], last["z"]], plan.path.position_m(1.0), atol=1e-12)


def test_eta_topic_is_thinned_to_the_export_rate_and_keeps_the_rest_phase():
    t = np.arange(12001) / 2000.0  # 2 kHz over 6 s
    idx = eta_indices(t, 500.0)
    assert np.all(np.diff(t[idx]) <= 1 / 500.0 + 1e-12) and np.allclose(np.diff(t[idx]), 1 / 500.0)
    assert idx[0] == 0 and idx[-1] == t.size - 1 and idx.size == 3001
    assert eta_indices(t, 5000.0).size == t.size  # never more than the samples there are


def test_mcap_corruption_is_detected(tmp_path):
    plan = make_plan(robot=False, options=ExportOptions(plots=False))
    export_plan(tmp_path / "o", plan)
    f = tmp_path / "o" / "run.mcap"
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(Exception):
        read_counts(f)


def test_free_tray_has_no_joint_files(tmp_path):
    plan = make_plan(robot=False, options=ExportOptions(plots=False))
    m = export_plan(tmp_path / "o", plan)
    assert not (tmp_path / "o" / "joints.csv").exists()
    assert not (tmp_path / "o" / "controller").exists()
    assert "/joint_states" not in m.mcap_messages
    assert set(m.files) == {"tray.csv", "run.mcap", "report.json"}


def test_plots_are_pngs(tmp_path):
    from dataclasses import replace

    plan = make_plan(options=ExportOptions(mcap=False))
    # stages.baseline.baseline_comparison's layout
    plan = replace(plan, baselines={"model": "NL", "baselines": {
        "modified_trapezoid": {"eta_max_m": [0.02, 0.021, 0.022]}, "ruckig": {"eta_max_m": [0.018] * 3}}})
    m = export_plan(tmp_path / "o", plan)
    pngs = sorted(p for p in m.files if p.startswith("plots/"))
    assert pngs == ["plots/baselines.png", "plots/joint_velocities.png", "plots/motion_law.png",
                    "plots/path_3d.png", "plots/sloshing_height.png"]
    for p in pngs:
        assert (tmp_path / "o" / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_failed_verification_writes_nothing(tmp_path):
    plan = make_plan(passed=False, options=NO_FILES)
    with pytest.raises(VerificationError):
        export_plan(tmp_path / "o", plan)
    assert not (tmp_path / "o").exists()


def test_joint_limit_violation_after_resampling_writes_nothing(tmp_path):
    slow = make_robot_path(qd_max_rad_s=np.full(6, 0.5))  # joint 1 needs ~1.4 rad/s
    plan = make_plan(options=NO_FILES, robot_path=slow)
    with pytest.raises(VerificationError, match="velocity"):
        export_plan(tmp_path / "o", plan)
    assert list(tmp_path.iterdir()) == []


def test_interrupted_export_leaves_no_outdir(tmp_path, monkeypatch):
    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(export_mod, "write_json", boom)  # the last file written
    with pytest.raises(KeyboardInterrupt):
        export_plan(tmp_path / "o", make_plan(options=NO_FILES))
    assert list(tmp_path.iterdir()) == []  # no OUTDIR, no temporary folder


def test_failed_export_keeps_previous_outdir(tmp_path, monkeypatch):
    out = tmp_path / "o"
    export_plan(out, make_plan(options=NO_FILES))
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}

    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(export_mod, "write_joint_trajectory", boom)
    with pytest.raises(RuntimeError):
        export_plan(out, make_plan(options=NO_FILES, t_end_s=2.0))
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o"]


def test_rerun_replaces_the_previous_output(tmp_path):
    out = tmp_path / "o"
    export_plan(out, make_plan(options=NO_FILES, t_end_s=2.0))
    (out / "stale.txt").write_text("from an older version")
    export_plan(out, make_plan(options=NO_FILES, robot=False, t_end_s=1.0))
    assert sorted(p.name for p in out.iterdir()) == ["report.json", "tray.csv"]  # nothing stale survives
    assert json.loads((out / "report.json").read_text())["t_end_s"] == 1.0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o"]


def test_refuses_to_replace_a_foreign_folder(tmp_path):
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "notes.txt").write_text("mine")
    with pytest.raises(SceneError, match="not a sloshplan output"):
        export_plan(tmp_path / "o", make_plan(options=NO_FILES))
    assert (tmp_path / "o" / "notes.txt").read_text() == "mine"


# --- with the real robot model: IK on the export grid, derivatives from the Jacobian -----------

FK_TOL_M = 1e-9
"""FK of the exported joints reproduces the tray pose (CSV keeps 12 significant digits)."""
TWIST_TOL = 1e-9
"""J(q) qd equals the tray's twist [r' sd; theta' sd e_z] (m/s, rad/s)."""


def _comau_plan(options, n_samples: int = 41):
    from sloshplan.robot import load_robot
    from sloshplan.stages.artifacts import GeometricPath, RobotPath

    robot = load_robot("comau-smartsix", tool_xyz_m=(0.0, 0.0, 0.108))
    ctrl = np.array([[0.1508, -0.6, 1.2176], [0.309971, -0.571156, 1.309497], [0.455164, -0.486296, 1.393324],
                     [0.570504, -0.353739, 1.459916], [0.64468, -0.186487, 1.502742]])
    path = GeometricPath(np.r_[np.zeros(5), np.ones(5)], ctrl, 4, 0.0, 0.5)
    s = np.linspace(0.0, 1.0, n_samples)
    q = np.array([1.319143, -0.329823, -2.086285, 0.0, -1.756462, 1.822449])
    qs, dqs = [], []
    for si in s:
        q = robot.ik(path.position_m(si), float(path.theta_rad(si)), q)
        tw = np.r_[path.derivative(si, 1), 0.0, 0.0, path.dtheta_ds_rad]
        qs.append(q)
        dqs.append(np.linalg.solve(robot.tray_jacobian(q), tw))
    rp = RobotPath(s=s, q_rad=np.array(qs), dq_ds_rad=np.array(dqs), d2q_ds2_rad=np.zeros((s.size, 6)),
                   joint_names=robot.joint_names, q_min_rad=robot.q_min_rad, q_max_rad=robot.q_max_rad,
                   qd_max_rad_s=robot.qd_max_rad_s)
    base = make_plan(options=options, t_end_s=2.0)
    from dataclasses import replace

    return replace(base, path=path, robot=robot, robot_path=rp,
                   verification=base.verification), robot


def test_joint_path_samples_too_coarse_for_the_path_are_named_not_called_a_branch_change(tmp_path):
    """IK on the export grid 2.7 mrad off a 201-sample q(s) near the end of a 320-control-point path
    was reported as a 'branch change?'; on the planned branch it is the samples' spacing."""
    plan, _ = _comau_plan(NO_FILES, n_samples=2)
    with pytest.raises(VerificationError, match=r"its 2 samples are too coarse .*raise motion.path_samples") as err:
        export_plan(tmp_path / "o", plan)
    assert "branch" not in str(err.value) and not (tmp_path / "o").exists()


def test_robot_joints_reproduce_the_tray_pose(tmp_path):
    plan, robot = _comau_plan(NO_FILES)
    m = export_plan(tmp_path / "o", plan)
    _, tray = _csv(tmp_path / "o" / "tray.csv")
    jheader, joints = _csv(tmp_path / "o" / "joints.csv")
    assert jheader[1:] == list(robot.joint_names)
    for k in range(0, joints.shape[0], 25):
        p, R = robot.tray_pose(joints[k, 1:])
        assert np.allclose(p, tray[k, 1:4], atol=FK_TOL_M, rtol=0)
        yaw = tray[k, 4]
        assert np.allclose(R, [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]],
                           atol=FK_TOL_M)
    # The IK correction of the Hermite-interpolated seed is small (no branch change).
    assert m.joint_peaks["ik_correction_max_rad"] < 1e-3
    doc = _load_yaml(tmp_path / "o" / "controller" / "joint_trajectory.yaml")
    for k in range(0, len(doc["points"]), 50):
        pt = doc["points"][k]
        t = pt["time_from_start"]["sec"] + pt["time_from_start"]["nanosec"] * 1e-9
        s, sd = float(plan.law.evaluate(t, 0)), float(plan.law.evaluate(t, 1))
        twist = np.r_[plan.path.derivative(s, 1) * sd, 0.0, 0.0, plan.path.dtheta_ds_rad * sd]
        assert np.allclose(robot.tray_jacobian(np.array(pt["positions"])) @ np.array(pt["velocities"]), twist,
                           atol=TWIST_TOL)
