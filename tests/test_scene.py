"""Scene file: validation, one-line errors naming file and key, conversions, JSON Schema."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import yaml

from sloshplan.errors import SceneError
from sloshplan.pipeline.scene import Scene, load_scene, parse_scene, scene_json_schema

BASE = {
    "name": "trajectory-1a",
    "robot": {"model": "comau-smartsix", "tool_xyz_m": [0.0, 0.0, 0.108],
              "q_seed_rad": [1.32, -0.33, -2.09, 0.0, -1.76, 1.82]},
    "tray": {"row": {"count": 8, "pitch_m": 0.09}},
    "container": {"radius_m": 0.035, "fill_height_m": 0.04,
                  "liquid": {"density_kg_m3": 1000.0, "viscosity_pa_s": 0.001}},
    "motion": {"kind": "path", "control_points_m": [[0.15, -0.6, 1.2], [0.6, 0.0, 1.5], [0.15, 0.6, 1.2]],
               "theta_rad": [0.0, 3.14159265]},
    "slosh": {"eta_limit_m": 0.015, "residual_ratio": 0.2},
}


def with_(path: str, value, base=BASE) -> dict:
    """BASE with the dotted key `path` set to `value` (value None deletes the key)."""
    data = copy.deepcopy(base)
    *parents, last = path.split(".")
    node = data
    for p in parents:
        node = node[p]
    if value is None:
        node.pop(last)
    else:
        node[last] = value
    return data


def test_contract_scene_parses_with_defaults():
    scene = parse_scene(BASE)
    assert isinstance(scene, Scene)
    assert scene.motion.degree == 4 and scene.motion.path_samples == 201
    assert scene.limits.tray_acceleration_m_s2 == 20.0 and scene.slosh.verify_model == "NL"
    assert scene.optimizer.n_intervals == 150 and scene.export.rate_hz == 500.0
    layout = scene.tray_layout()
    assert layout.count == 8
    np.testing.assert_allclose(layout.offsets_m[[0, -1], 0], [-0.315, 0.315], atol=1e-15)
    assert scene.container_spec().radius_m == 0.035
    assert scene.slosh_limits().residual_limit_m == pytest.approx(0.003)
    spec = scene.motion_spec()
    assert spec.control_points_m.shape == (3, 3) and spec.theta_end_rad == 3.14159265
    assert scene.timing_limits().yaw_rate_rad_s == 10.0


@pytest.mark.parametrize("path,value,key,fragment", [
    ("container.radius_m", -0.01, "container.radius_m", "must be > 0 (got -0.01)"),
    ("container.fill_height_m", 0.0, "container.fill_height_m", "must be > 0"),
    ("container.radius_m", 1e-9, "container.radius_m", "1e-09 m is below 1 mm, where surface tension"),
    ("container.fill_height_m", 0.0009, "container.fill_height_m", "0.0009 m is below 1 mm"),
    ("container.wall_height_m", 0.03, "container.fill_height_m", "below wall_height_m"),
    ("slosh.residual_ratio", 1.5, "slosh.residual_ratio", "<= 1"),
    ("slosh.residual_ratio", 5e-324, "slosh.residual_ratio", ">= 0.001"),  # divided the guess search by zero
    ("container.friction", {"mu": 0.4, "mass_kg": 0.2, "com_height_m": 1.27e-308}, "container.friction.com_height_m",
     ">= 0.001"),  # made the non-tip rows NaN
    ("slosh.eta_limit_m", float("nan"), "slosh.eta_limit_m", "finite"),
    ("slosh.eta_limit_m", float("inf"), "slosh.eta_limit_m", "finite"),
    ("slosh.eta_limit_m", "0.015", "slosh.eta_limit_m", "must be a number"),
    ("slosh.eta_limit_m", True, "slosh.eta_limit_m", "must be a number"),
    ("slosh.color", "red", "slosh.color", "unknown key"),
    ("slosh.eta_limit_m", None, "slosh.eta_limit_m", "required key is missing"),
    ("motion.kind", "spline", "motion.kind", "must be one of"),
    ("motion.control_points_m", [[0, 0, 0]], "motion.control_points_m", "at least 2"),
    ("motion.control_points_m", [[0, 0, 0], [1, 0]], "motion.control_points_m[1]", "[x, y, z] point"),
    ("motion.theta_rad", [0.0], "motion.theta_rad", "at least 2"),
    ("motion.volume_radius_m", 0.05, "motion.volume_radius_m", "only used by kind volumes"),
    ("tray.row.pitch_m", 0.05, "tray.row.pitch_m", "overlap"),
    ("tray.containers_xy_m", [[0, 0]], "tray", "exactly one of row or containers_xy_m"),
    ("robot.q_seed_rad", [0.0, 1.0], "robot.q_seed_rad", "6 joints"),
    ("robot.velocity_scale", 0.0, "robot.velocity_scale", "> 0"),
    ("name", "a b/c", "name", "must match"),
])
def test_invalid_values_name_the_key(path, value, key, fragment):
    with pytest.raises(SceneError) as info:
        parse_scene(with_(path, value), file="scene.yaml")
    err = info.value
    assert err.key == key
    assert err.file == "scene.yaml"
    line = err.one_line()
    assert "\n" not in str(err)
    assert line.startswith(f"scene.yaml: {key}: ")
    assert fragment in line


def test_motion_kinds_need_their_keys():
    wp = with_("motion", {"kind": "waypoints", "control_points_m": [[0, 0, 0], [1, 0, 0]]})
    with pytest.raises(SceneError, match="control_points_m: not used by kind waypoints"):
        parse_scene(wp)
    vol = with_("motion", {"kind": "volumes", "points_m": [[0, 0, 0], [1, 0, 0], [2, 0, 0]]})
    with pytest.raises(SceneError) as info:
        parse_scene(vol)
    assert info.value.key == "motion.volume_radius_m"
    both = with_("motion.points_m", [[0, 0, 0], [1, 0, 0]])
    with pytest.raises(SceneError, match="exactly one of control_points_m or points_m"):
        parse_scene(both)
    dup = with_("motion", {"kind": "waypoints", "points_m": [[0, 0, 0], [1, 0, 0], [1, 0, 0]]})
    with pytest.raises(SceneError) as info:
        parse_scene(dup)
    assert info.value.key == "motion.points_m[2]"


def test_containers_xy_overlap_and_friction():
    data = with_("tray", {"containers_xy_m": [[0.0, 0.0], [0.05, 0.0]]})
    with pytest.raises(SceneError) as info:
        parse_scene(data)
    assert info.value.key == "tray.containers_xy_m" and "containers 0 and 1 overlap" in str(info.value)
    ok = with_("tray", {"containers_xy_m": [[0.0, 0.0], [0.07, 0.0]]})  # exactly touching: allowed
    ok["container"]["friction"] = {"mu": 0.42, "mass_kg": 0.197, "com_height_m": 0.0281}
    scene = parse_scene(ok)
    assert scene.tray_layout().count == 2 and scene.container.friction.mu == 0.42


def test_joint_limits_moveit_style():
    limits = {"joint_1": {"has_velocity_limits": True, "max_velocity": 2.0,
                          "has_acceleration_limits": True, "max_acceleration": 5.0}}
    scene = parse_scene(with_("robot.joint_limits", limits))
    kwargs = scene.robot.load_kwargs()
    assert kwargs["joint_limits"]["joint_1"]["max_acceleration"] == 5.0
    bad = {"joint_1": {"has_position_limits": True, "min_position": 1.0, "max_position": -1.0}}
    with pytest.raises(SceneError) as info:
        parse_scene(with_("robot.joint_limits", bad))
    assert info.value.key == "robot.joint_limits.joint_1.max_position"


def test_a_urdf_path_is_relative_to_the_scene_file_and_a_leading_tilde_is_home(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    at = lambda model: parse_scene(with_("robot.model", model)).robot.load_kwargs(base_dir=tmp_path / "scenes")  # noqa: E731
    assert at("~/robots/arm.urdf")["model"] == str(tmp_path / "home/robots/arm.urdf")  # was scenes/~/robots/...
    assert at("robots/arm.urdf")["model"] == str(tmp_path / "scenes/robots/arm.urdf")
    assert at("/abs/arm.urdf")["model"] == "/abs/arm.urdf"
    assert at("comau-smartsix")["model"] == "comau-smartsix"


def test_load_scene_file_errors(tmp_path):
    missing = tmp_path / "nope.yaml"
    with pytest.raises(SceneError, match="no such scene file") as info:
        load_scene(missing)
    assert info.value.file == str(missing)
    broken = tmp_path / "broken.yaml"
    broken.write_text("name: x\ntray: [1, 2\n")
    with pytest.raises(SceneError, match=r"YAML syntax error at line \d+") as info:
        load_scene(broken)
    assert str(broken) in info.value.one_line()
    scalar = tmp_path / "scalar.yaml"
    scalar.write_text("just a string\n")
    with pytest.raises(SceneError, match="must be a mapping"):
        load_scene(scalar)
    dupkey = tmp_path / "dup.yaml"
    dupkey.write_text(yaml.safe_dump(BASE) + "name: again\n")
    with pytest.raises(SceneError, match="duplicated key 'name'"):
        load_scene(dupkey)
    good = tmp_path / "scene.yaml"
    good.write_text(yaml.safe_dump(with_("container.radius_m", -0.01)))
    with pytest.raises(SceneError) as info:
        load_scene(good)
    assert info.value.one_line().startswith(f"{good}: container.radius_m: must be > 0 (got -0.01)")
    good.write_text(yaml.safe_dump(BASE))
    assert load_scene(good).name == "trajectory-1a"


def test_json_schema_lists_the_keys():
    schema = scene_json_schema()
    json.dumps(schema)  # serializable
    assert set(schema["required"]) == {"name", "tray", "container", "motion", "slosh"}
    assert schema["additionalProperties"] is False
    assert "robot" in schema["properties"] and "limits" in schema["properties"]
