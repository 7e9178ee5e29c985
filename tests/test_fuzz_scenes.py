"""Property-based tests of the command line (hypothesis): generated valid scenes (layouts,
paths, containers, limits) and broken ones (wrong types, out-of-range, deleted keys, NaN, huge
and tiny values, unknown keys).

Every `check` and every `run` ends with exit 0, 2 or 3; a failure prints exactly one stderr line,
never a traceback; exit 2 writes nothing; exit 3 writes report.json only. The `run` examples are
kept small (few intervals, short rest, low export rate, no plots) and run in-process under the
scene's own budgets (a time budget of RUN_BUDGET_S and the memory budget)."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any

import yaml
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from sloshplan.pipeline import cli

CHECK_EXAMPLES = 300
RUN_EXAMPLES = 40
RUN_BUDGET_S = 20.0
EXIT_CODES = (0, 2, 3)
COMMON = {"deadline": None, "derandomize": True, "database": None,
          "suppress_health_check": [HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                    HealthCheck.data_too_large]}

# ---------------------------------------------------------------------------------------------
# Strategies
# ---------------------------------------------------------------------------------------------

finite = st.floats(allow_nan=False, allow_infinity=False)


@st.composite
def layouts(draw: Any, radius_m: float) -> dict:
    if draw(st.booleans()):
        count = draw(st.integers(1, 4))
        pitch = draw(st.floats(2.0 * radius_m * 1.05, 0.3))
        return {"row": {"count": count, "pitch_m": pitch}}
    cells = draw(st.lists(st.tuples(st.integers(-1, 1), st.integers(-1, 1)), min_size=1, max_size=4, unique=True))
    spacing = 2.0 * radius_m * 1.1
    return {"containers_xy_m": [[i * spacing, j * spacing] for i, j in cells]}


@st.composite
def paths(draw: Any) -> dict:
    start = [draw(st.floats(-1.0, 1.0)), draw(st.floats(-1.0, 1.0)), draw(st.floats(0.5, 1.5))]
    points = [start]
    for _ in range(draw(st.integers(2, 5))):
        step = [draw(st.floats(-0.25, 0.25)) for _ in range(3)]
        if math.hypot(*step) < 0.02:
            step[0] += 0.05
        points.append([a + b for a, b in zip(points[-1], step)])
    degree = draw(st.integers(2, min(4, len(points) - 1)))
    return {"kind": "path", "control_points_m": points, "degree": degree,
            "theta_rad": [0.0, draw(st.floats(-3.0, 3.0))]}


ARC_START = [[0.1508, -0.6, 1.2176], [0.309971, -0.571156, 1.309497], [0.455164, -0.486296, 1.393324],
             [0.570504, -0.353739, 1.459916], [0.64468, -0.186487, 1.502742]]
"""The first control points of the thesis' Path 1, in reach of the shipped Comau SMART-SiX."""
COMAU = {"model": "comau-smartsix", "tool_xyz_m": [0.0, 0.0, 0.108],
         "q_seed_rad": [1.319143, -0.329823, -2.086285, 0.0, -1.756462, 1.822449]}


@st.composite
def robot_paths(draw: Any) -> dict:
    n = draw(st.integers(3, 5))
    jitter = st.floats(-0.02, 0.02)
    points = [[c + draw(jitter) for c in p] for p in ARC_START[:n]]
    return {"kind": "path", "control_points_m": points, "degree": draw(st.integers(2, n - 1)),
            "theta_rad": [0.0, draw(st.floats(-0.5, 0.5))]}


@st.composite
def valid_scenes(draw: Any) -> dict:
    radius = draw(st.floats(0.02, 0.05))
    container: dict[str, Any] = {"radius_m": radius, "fill_height_m": draw(st.floats(0.02, 0.1))}
    if draw(st.booleans()):
        container["friction"] = {"mu": draw(st.floats(0.2, 1.0)), "mass_kg": draw(st.floats(0.05, 1.0)),
                                 "com_height_m": draw(st.floats(0.01, 0.06))}
    robot = draw(st.integers(0, 3)) == 0  # one scene in four on the Comau
    rate = draw(st.sampled_from([50.0, 100.0, 200.0]))
    scene = {
        "name": draw(st.from_regex(r"[a-z][a-z0-9_-]{0,12}", fullmatch=True)),
        "tray": draw(layouts(radius)),
        "container": container,
        "motion": draw(robot_paths() if robot else paths()),
        "slosh": {"eta_limit_m": draw(st.floats(0.008, 0.05)), "rest_s": draw(st.floats(0.2, 1.0))},
        "limits": {"tray_velocity_m_s": draw(st.floats(0.5, 3.0)),
                   "tray_acceleration_m_s2": draw(st.floats(2.0, 20.0))},
        "optimizer": {"model": draw(st.sampled_from(["NL", "Lp"])), "n_intervals": draw(st.integers(10, 24)),
                      "max_rounds": draw(st.integers(1, 3)), "max_solve_s": 10.0},
        "export": {"rate_hz": rate, "hold_s": draw(st.integers(0, 20)) / rate, "plots": False, "mcap": False},
        "budget": {"max_run_s": RUN_BUDGET_S},
    }
    if robot:
        scene["robot"] = copy.deepcopy(COMAU)
        scene["motion"]["path_samples"] = 51
    return scene


JUNK = st.one_of(st.none(), st.booleans(), st.text(max_size=5), st.just(float("nan")), st.just(float("inf")),
                 st.just(-float("inf")), st.just(1e300), st.just(-1e300), st.just(1e-300), st.just(0),
                 st.just(-1), st.integers(-10**12, 10**12), finite, st.just([]), st.just({}),
                 st.lists(finite, max_size=4))


def _paths_to_leaves(node: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix] if prefix else []
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths_to_leaves(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths_to_leaves(v, prefix + (i,))
    return out


def _parent(scene: Any, path: tuple) -> Any:
    node = scene
    for k in path[:-1]:
        node = node[k]
    return node


@st.composite
def broken_scenes(draw: Any) -> dict:
    """A valid scene with one to three mutations: a value replaced by junk or by a huge or tiny
    multiple of itself, a key deleted, an unknown key added."""
    scene = copy.deepcopy(draw(valid_scenes()))
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(_paths_to_leaves(scene)))
        parent, key = _parent(scene, path), path[-1]
        action = draw(st.sampled_from(["junk", "scale", "delete", "unknown"]))
        if action == "junk":
            parent[key] = draw(JUNK)
        elif action == "scale" and isinstance(parent[key], (int, float)) and not isinstance(parent[key], bool):
            parent[key] = parent[key] * draw(st.sampled_from([1e9, -1e9, 1e-9, 1e3, -1.0, 0.0]))
        elif action == "delete" and isinstance(parent, dict):
            del parent[key]
        elif isinstance(parent, dict):
            parent[draw(st.text("abcxyz_", min_size=1, max_size=6))] = draw(JUNK)
        if not isinstance(scene, dict):
            break
    return scene


# ---------------------------------------------------------------------------------------------
# Properties
# ---------------------------------------------------------------------------------------------


def _write(tmp: Path, scene: dict) -> Path:
    path = tmp / "scene.yaml"
    path.write_text(yaml.safe_dump(scene, allow_unicode=True))
    return path


def _assert_clean(res: Any, allowed: tuple[int, ...] = EXIT_CODES) -> None:
    assert res.exit_code in allowed, (res.exit_code, res.stderr, res.exception)
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    assert "Traceback" not in res.stderr
    if res.exit_code != 0:
        assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    else:
        assert res.stderr.strip() == "", res.stderr


def _check(tmp: Path, scene: dict, allowed: tuple[int, ...] = EXIT_CODES) -> int:
    res = CliRunner().invoke(cli.app, ["check", str(_write(tmp, scene))])
    _assert_clean(res, allowed)
    if res.exit_code == 0:
        _stage_inputs(scene)
    return res.exit_code


def _stage_inputs(data: dict) -> None:
    """A scene that passes validation builds every stage's input without error (no ValueError
    later, after planning, where it would be an internal error)."""
    from sloshplan.pipeline.run import export_options, scene_budget
    from sloshplan.pipeline.scene import parse_scene
    from sloshplan.stages.refine import RefineOptions

    scene = parse_scene(data)
    scene.container_spec(), scene.tray_layout(), scene.slosh_limits(), scene.motion_spec()
    scene.timing_limits(), RefineOptions.from_scene(scene), export_options(scene), scene_budget(scene)


@settings(max_examples=CHECK_EXAMPLES // 2, **COMMON)
@given(scene=valid_scenes())
def test_check_accepts_generated_valid_scenes(tmp_path_factory, scene):
    _check(tmp_path_factory.mktemp("c"), scene, allowed=(0,))


@settings(max_examples=CHECK_EXAMPLES // 2, **COMMON)
@given(scene=broken_scenes())
def test_check_of_broken_scenes_ends_cleanly(tmp_path_factory, scene):
    _check(tmp_path_factory.mktemp("b"), scene)


def _run(tmp: Path, scene: dict) -> int:
    out = tmp / "out"
    res = CliRunner().invoke(cli.app, ["run", str(_write(tmp, scene)), "-o", str(out)])
    _assert_clean(res)
    if res.exit_code == 2:
        assert not out.exists()  # bad input writes nothing
    elif res.exit_code == 3:
        assert sorted(p.name for p in out.iterdir()) == ["report.json"]
        assert json.loads((out / "report.json").read_text())["exit_code"] == 3
    else:
        assert (out / "tray.csv").is_file() and (out / "report.json").is_file()
    assert not list(tmp.glob(".out.*"))  # no partial or old folder left behind
    return res.exit_code


RUNAWAY_GUESS = {  # found by a random (not derandomized) run of this test: the feasible-guess search
    # rolled the NL model out on a 10-interval grid too coarse for it; its energy overflowed float64
    # (a RuntimeWarning, so an internal error here): now exit 3, the grid named as too coarse
    "name": "a", "tray": {"containers_xy_m": [[0.0, 0.0]]},
    "container": {"radius_m": 0.03125, "fill_height_m": 0.0625},
    "motion": {"kind": "path", "degree": 2, "theta_rad": [0.0, 0.0],
               "control_points_m": [[0.0, 0.0, 1.0], [0.05, 0.0, 1.0], [0.1, 0.0, 1.0], [0.15, 0.0, 1.0],
                                    [0.4, 0.0, 1.21875]]},
    "slosh": {"eta_limit_m": 0.015625, "rest_s": 1.0},
    "limits": {"tray_velocity_m_s": 0.5, "tray_acceleration_m_s2": 2.0},
    "optimizer": {"model": "NL", "n_intervals": 10, "max_rounds": 1, "max_solve_s": 10.0},
    "export": {"rate_hz": 50.0, "hold_s": 0.0, "plots": False, "mcap": False}, "budget": {"max_run_s": 20.0}}


VERTICAL_MOVE = {  # found the same way: straight up, so nothing sloshes, not even the baselines; the
    # peak cut vs each baseline (eq. 5.9) is then undefined for every container (np.nanmin of
    # all-NaN warned): now no peak-cut figure
    **RUNAWAY_GUESS,
    "motion": {"kind": "path", "degree": 2, "theta_rad": [0.0, 0.0],
               "control_points_m": [[0.0, 0.0, 1.0], [0.0, 0.0, 1.25], [0.0, 0.0, 1.5]]},
    "slosh": {"eta_limit_m": 0.03125, "rest_s": 1.0},
    "limits": {"tray_velocity_m_s": 1.0, "tray_acceleration_m_s2": 2.0}}


@settings(max_examples=RUN_EXAMPLES // 2, **COMMON)
@given(scene=valid_scenes())
@example(scene=RUNAWAY_GUESS)
@example(scene=VERTICAL_MOVE)
def test_run_of_generated_valid_scenes_ends_cleanly(tmp_path_factory, scene):
    _run(tmp_path_factory.mktemp("r"), scene)


SUBNORMAL_COM = {  # found the same way (a "scale" edit): a centre of mass 1.3e-308 m above the tray made
    # the non-tip capacity (R / h_G)^2 infinite and the OCP's rows NaN; IPOPT stopped at
    # Invalid_Number_Detected, blamed on the grid, and CasADi's NaN warnings went to stderr: now exit 2
    **RUNAWAY_GUESS,
    "container": {"radius_m": 0.03125, "fill_height_m": 0.0625,
                  "friction": {"mu": 1.0, "mass_kg": 1.0, "com_height_m": 1.270527337026383e-308}},
    "motion": {"kind": "path", "degree": 2, "theta_rad": [0.0, 0.0], "path_samples": 51,
               "control_points_m": [[0.1508, -0.6, 1.2176], [0.309971, -0.571156, 1.309497],
                                    [0.455164, -0.486296, 1.393324]]},
    "slosh": {"eta_limit_m": 0.03125, "rest_s": 1.0},
    "limits": {"tray_velocity_m_s": 1.0, "tray_acceleration_m_s2": 2.0},
    "robot": {"model": "comau-smartsix", "tool_xyz_m": [0.0, 0.0, 0.108],
              "q_seed_rad": [1.319143, -0.329823, -2.086285, 0.0, -1.756462, 1.822449]}}


@settings(max_examples=RUN_EXAMPLES // 2, **COMMON)
@given(scene=broken_scenes())
@example(scene=SUBNORMAL_COM)
def test_run_of_broken_scenes_ends_cleanly(tmp_path_factory, scene):
    _run(tmp_path_factory.mktemp("rb"), scene)


@settings(max_examples=50, **COMMON)
@given(scene=valid_scenes(), rate=st.floats(1.0, 10000.0), hold=st.floats(0.0, 60.0))
def test_any_export_timing_is_valid_or_named(tmp_path_factory, scene, rate, hold):
    """Any rate and hold in their ranges: accepted (and the export options build) or rejected
    naming export.hold_s, never an error after planning."""
    scene["export"].update(rate_hz=rate, hold_s=hold)
    res = CliRunner().invoke(cli.app, ["check", str(_write(tmp_path_factory.mktemp("h"), scene))])
    _assert_clean(res, (0, 2))
    if res.exit_code == 2:
        assert "export." in res.stderr, res.stderr
    else:
        _stage_inputs(scene)
