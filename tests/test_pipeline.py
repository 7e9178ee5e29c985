"""The runner (pipeline/run.py): stage order, records, error capture, exit-3 report, end to end.

The first tests replace every stage by a fake returning fabricated artifacts, so they check the
sequencing alone; the end-to-end tests at the bottom run the real stages.
"""

from __future__ import annotations

import json
import sys
import types
from pathlib import Path
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest

from export_fixtures import make_law, make_path, make_robot_path, make_tray, make_verification
from sloshplan.errors import BudgetError, InfeasibleError, SceneError, SolverError, UnreachableError
from sloshplan.pipeline.run import STAGES, plan_and_export, run
from sloshplan.stages.artifacts import ContainerSpec, SloshLimits

REPO = Path(__file__).resolve().parents[1]
SCENES = REPO / "data" / "scenes"


def _fake_scene(robot: bool = False) -> SimpleNamespace:
    robot_ns = SimpleNamespace(load_kwargs=lambda base_dir=None: {"model": "fake"}, q_seed_rad=None) if robot else None
    return SimpleNamespace(
        name="fake-scene", robot=robot_ns, motion=SimpleNamespace(path_samples=51),
        motion_spec=lambda: "spec", timing_limits=lambda: "limits", tray_layout=make_tray,
        container_spec=lambda: ContainerSpec(0.035, 0.04), slosh_limits=lambda: SloshLimits(0.015),
        slosh=SimpleNamespace(verify_model="NL", rest_s=3.0),
        export=SimpleNamespace(rate_hz=100.0, controller_units="rad", hold_s=1.0, joint_offsets_rad=None,
                               plots=False, mcap=True))


@dataclass(frozen=True)
class _Refinement:
    law: object
    verification: object
    rounds: int
    solve_time_s: float
    build_time_s: float
    history: tuple
    baselines: dict


class _Stages:
    """Fake stage modules installed into sys.modules; `calls` records the order they ran in."""

    def __init__(self, monkeypatch, *, fail: str | None = None, exc: Exception | None = None,
                 passed: bool = True, baselines: dict | None = None):
        self.calls: list[str] = []
        self.t_end = 1.5
        path, rp = make_path(), make_robot_path()

        def maybe_fail(name):
            self.calls.append(name)
            if name == fail:
                raise exc

        def build_path(spec):
            maybe_fail("path")
            assert spec == "spec"
            return path

        def load_robot(model, **kw):
            assert model == "fake"
            return SimpleNamespace(name="fake-robot")

        def follow_path(p, robot, *, q_seed_rad, n_samples, previous=None):
            maybe_fail("joints")
            assert p is path and n_samples == 51 and previous is None
            return rp

        def motion_summary(robot_path, law):
            assert robot_path is rp and law.t_end_s == self.t_end
            return {"qd_ratio_max": 0.5}

        def time_optimal(p, robot_path, limits):
            maybe_fail("timing")
            assert p is path and limits == "limits"
            return make_law(1.0)

        class RefineOptions:
            @classmethod
            def from_scene(cls, scene):
                return cls()

        def refine(p, robot_path, tray, constants, limits, options, *, guess):
            maybe_fail("refine")
            assert guess.t_end_s == 1.0 and constants.radius_m == 0.035
            law = make_law(self.t_end)
            return _Refinement(law=law, verification=make_verification(self.t_end, tray, passed=passed),
                               rounds=2, solve_time_s=0.25, build_time_s=0.1,
                               history=({"round": 1}, {"round": 2}),
                               baselines={"from": "refine"} if baselines is None else baselines)

        def baseline_laws(p, robot_path, duration_s):
            maybe_fail("baselines")
            assert p is path and duration_s == self.t_end
            return {"modified_trapezoid": make_law(duration_s)}

        def baseline_comparison(p, tray, constants, limits, ver, laws, *, model, rest_s):
            return {"model": model, "baselines": {"modified_trapezoid": {
                "eta_max_m": [0.02] * tray.count, "gamma_min_percent": 30.0, "gamma_max_percent": 40.0}}}

        mods = {"sloshplan.stages.path": {"build_path": build_path},
                "sloshplan.robot": {"load_robot": load_robot},
                "sloshplan.stages.joints": {"follow_path": follow_path, "motion_summary": motion_summary},
                "sloshplan.stages.timing": {"time_optimal": time_optimal},
                "sloshplan.stages.refine": {"RefineOptions": RefineOptions, "refine": refine},
                "sloshplan.stages.baseline": {"baseline_laws": baseline_laws,
                                              "baseline_comparison": baseline_comparison}}
        for name, attrs in mods.items():
            mod = types.ModuleType(name)
            mod.__dict__.update(attrs)
            monkeypatch.setitem(sys.modules, name, mod)


@pytest.mark.parametrize("robot", [False, True])
def test_stages_run_in_order_with_records(monkeypatch, robot):
    fake = _Stages(monkeypatch)
    events = []
    res = run(_fake_scene(robot), progress=lambda name, ev, rec: events.append((name, ev)))
    assert res.ok and res.error is None
    assert [r.name for r in res.records] == list(STAGES)
    assert fake.calls == (["path", "joints", "timing", "refine"] if robot else ["path", "timing", "refine"])
    assert res.record("joints").status == ("ok" if robot else "skipped")
    assert res.record("baselines").status == "skipped"  # refine brought its own
    assert all(r.wall_s >= 0 for r in res.records)
    assert res.record("refine").diagnostics["rounds"] == 2
    ran = [n for n in STAGES if (n != "joints" or robot) and n not in ("baselines", "p2p")]  # skipped: no events
    assert events == [(n, ev) for n in ran for ev in ("start", "done")]
    assert res.law.t_end_s == fake.t_end and res.timing.t_end_s == 1.0
    if robot:  # what the timed plan asks of the joints, added to the joints record after refine
        assert res.record("joints").diagnostics["motion"] == {"qd_ratio_max": 0.5}


def test_baselines_stage_runs_when_refine_has_none(monkeypatch, tmp_path):
    from sloshplan.pipeline.report import summary_rows

    fake = _Stages(monkeypatch, baselines={})
    res = run(_fake_scene())
    assert fake.calls[-1] == "baselines" and res.record("baselines").status == "ok"
    assert res.refinement.baselines["baselines"]["modified_trapezoid"]["gamma_min_percent"] == 30.0
    rows = dict(summary_rows(res))
    assert rows["t_end"] == "1.5000 s" and rows["kinematic bound (toppra)"] == "1.0000 s"
    assert "limits 15.0 / 3.0" in rows["container 2 peak / residual"]
    assert rows["peak cut vs modified_trapezoid"].startswith("30 to 40 %")
    # A failing baseline is recorded but does not cost the plan.
    _Stages(monkeypatch, baselines={}, fail="baselines", exc=SolverError("x", solver="ruckig", status="bad"))
    res = run(_fake_scene())
    assert res.ok and res.record("baselines").status == "failed" and res.refinement.baselines == {}


def test_until_stops_after_the_named_stage(monkeypatch):
    fake = _Stages(monkeypatch)
    res = run(_fake_scene(), until="timing")
    assert fake.calls == ["path", "timing"] and res.refinement is None and res.timing is not None
    with pytest.raises(ValueError):
        run(_fake_scene(), until="nowhere")


@pytest.mark.parametrize("stage, exc", [
    ("joints", UnreachableError("tray pose out of reach at s = 0.42", s=0.42, joint="joint_2", sigma_min=1e-4)),
    ("timing", InfeasibleError("joint velocity limit", constraint="qd_max")),
    ("refine", SolverError("sloshing OCP failed", solver="ipopt", status="Infeasible_Problem_Detected")),
])
def test_stage_error_is_recorded_and_stops(monkeypatch, stage, exc):
    fake = _Stages(monkeypatch, fail=stage, exc=exc)
    res = run(_fake_scene(robot=True))
    assert res.error is exc and res.failed_stage == stage
    assert fake.calls[-1] == stage
    rec = res.records[-1]
    assert rec.name == stage and rec.status == "failed"
    assert rec.diagnostics["error"] == type(exc).__name__


def _wrapped_overrun() -> SystemError:
    """What the backstop's BudgetError looks like when it fires inside a C extension's call back
    into Python (CasADi's DM.__array__): a SystemError caused by it."""
    try:
        try:
            raise BudgetError("the run used up its time budget of 1.5 s (budget.max_run_s)",
                              key="budget.max_run_s", limit=1.5)
        except BudgetError as inner:
            raise SystemError("<function DM.__array__> returned a result with an exception set") from inner
    except SystemError as outer:
        return outer


def test_a_budget_overrun_wrapped_by_a_c_extension_is_the_budget_error(monkeypatch):
    wrapped = _wrapped_overrun()
    _Stages(monkeypatch, fail="timing", exc=wrapped)
    res = run(_fake_scene(robot=True))
    assert res.error is wrapped.__cause__ and res.error.exit_code == 3 and res.failed_stage == "timing"
    assert res.records[-1].status == "failed" and res.records[-1].diagnostics["error"] == "BudgetError"
    _Stages(monkeypatch, fail="timing", exc=SystemError("a real bug"))  # anything else still propagates
    with pytest.raises(SystemError, match="a real bug"):
        run(_fake_scene(robot=True))


def test_failed_verification_is_an_error(monkeypatch):
    _Stages(monkeypatch, passed=False)
    res = run(_fake_scene())
    assert res.failed_stage == "refine" and type(res.error).__name__ == "VerificationError"
    assert res.verification is not None and not res.verification.passed


def _patch_loader(monkeypatch, scene):
    mod = types.ModuleType("sloshplan.pipeline.scene")
    mod.load_scene = lambda path: scene
    monkeypatch.setitem(sys.modules, "sloshplan.pipeline.scene", mod)


def test_plan_and_export_writes_the_plan(monkeypatch, tmp_path):
    _Stages(monkeypatch)
    _patch_loader(monkeypatch, _fake_scene(robot=True))
    res = plan_and_export("fake.yaml", tmp_path / "out")
    assert res.ok and res.records[-1].name == "export" and res.records[-1].status == "ok"
    out = tmp_path / "out"
    assert (out / "controller" / "fake-scene_joints.txt").is_file() and (out / "joints.csv").is_file()
    rep = json.loads((out / "report.json").read_text())
    assert rep["status"] == "planned" and rep["t_end_s"] == 1.5 and rep["solve_time_s"] == 0.25
    assert list(rep["stages"]) == [*STAGES, "export"]
    assert rep["scene_file"] == "fake.yaml" and rep["timing"]["t_end_s"] == 1.0


def test_a_wrapped_overrun_outside_the_stages_ends_with_exit_3_and_report_only(monkeypatch, tmp_path):
    """The backstop firing in the export (a C extension's call back into Python): report.json
    only, the BudgetError's exit code; another error still propagates."""
    import sloshplan.stages.export as export_mod

    _Stages(monkeypatch)
    _patch_loader(monkeypatch, _fake_scene(robot=True))
    wrapped = _wrapped_overrun()

    def overrun(*args, **kwargs):
        raise wrapped

    monkeypatch.setattr(export_mod, "export_plan", overrun)
    res = plan_and_export("fake.yaml", tmp_path / "out")
    assert res.error is wrapped.__cause__ and res.error.exit_code == 3
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["report.json"]
    assert json.loads((tmp_path / "out" / "report.json").read_text())["exit_code"] == 3


@pytest.mark.parametrize("stage, exc, status", [
    ("refine", SolverError("sloshing OCP failed", solver="ipopt", status="Infeasible_Problem_Detected"),
     "Infeasible_Problem_Detected"),
    ("joints", UnreachableError("tray pose out of reach at s = 0.42", s=0.42, joint="joint_2"), None),
])
def test_exit3_writes_report_only(monkeypatch, tmp_path, stage, exc, status):
    _Stages(monkeypatch, fail=stage, exc=exc)
    _patch_loader(monkeypatch, _fake_scene(robot=True))
    out = tmp_path / "out"
    res = plan_and_export("fake.yaml", out)
    assert res.error is exc
    assert sorted(p.name for p in out.iterdir()) == ["report.json"]  # no controller, no joints.csv
    rep = json.loads((out / "report.json").read_text())
    assert rep["status"] == "failed" and rep["exit_code"] == 3 and rep["failed_stage"] == stage
    assert rep["why"] == exc.one_line() and rep["solver_status"] == status
    assert rep["stages"][stage]["status"] == "failed"


def test_failed_verification_report_has_the_numbers(monkeypatch, tmp_path):
    _Stages(monkeypatch, passed=False)
    _patch_loader(monkeypatch, _fake_scene(robot=True))
    out = tmp_path / "out"
    res = plan_and_export("fake.yaml", out)
    assert res.error.exit_code == 3
    rep = json.loads((out / "report.json").read_text())
    assert rep["verify"]["passed"] is False
    assert len(rep["verify"]["containers"]) == 3
    assert rep["verify"]["eta_max_m"] > rep["verify"]["eta_limit_m"]
    assert not (out / "controller").exists()


def test_exit3_replaces_a_previous_plan(monkeypatch, tmp_path):
    _Stages(monkeypatch)
    _patch_loader(monkeypatch, _fake_scene(robot=True))
    out = tmp_path / "out"
    assert plan_and_export("fake.yaml", out).ok
    _Stages(monkeypatch, fail="refine", exc=SolverError("x", solver="ipopt", status="Maximum_Iterations_Exceeded"))
    plan_and_export("fake.yaml", out)
    assert sorted(p.name for p in out.iterdir()) == ["report.json"]  # the old controller file is gone


def test_bad_input_from_a_stage_writes_nothing(monkeypatch, tmp_path):
    _Stages(monkeypatch, fail="path", exc=SceneError("degenerate path", key="motion.control_points_m"))
    _patch_loader(monkeypatch, _fake_scene())
    with pytest.raises(SceneError):
        plan_and_export("fake.yaml", tmp_path / "out")
    assert list(tmp_path.iterdir()) == []


# --- the real stages ---------------------------------------------------------------------------

SMALL_ROBOT = Path(__file__).resolve().parent / "pipeline_scenes" / "small_robot.yaml"


def test_real_stages_until_timing():
    from sloshplan.pipeline.scene import load_scene

    res = run(load_scene(SMALL_ROBOT), until="timing")
    assert res.ok and [r.name for r in res.records] == ["path", "joints", "timing"]
    assert res.robot_path.joint_names == res.robot.joint_names
    assert res.timing.t_end_s > 0 and res.refinement is None


def test_real_stages_plan_and_export(tmp_path):
    res = plan_and_export(SMALL_ROBOT, tmp_path / "out")
    assert res.ok, res.error
    assert [r.name for r in res.records] == [*STAGES, "export"]
    assert all(r.status in ("ok", "skipped") for r in res.records)
    assert res.law.t_end_s >= res.timing.t_end_s  # the toppra law is the lower bound
    assert res.verification.passed and len(res.verification.containers) == 2
    assert all(c.eta_max_m <= res.verification.eta_limit_m for c in res.verification.containers)
    n = int(np.ceil(500 * res.law.t_end_s - 1e-9)) + 1
    assert res.manifest.rows["joints.csv"] == n
    assert res.manifest.mcap_messages["/joint_states"] == n
    assert max(res.manifest.joint_peaks["qd_ratio_max"]) <= 1.0
