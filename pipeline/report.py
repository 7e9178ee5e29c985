"""report.json for runs that produced no plan, and the end-of-run summary rows for the CLI.

A planned run's report is written by the export stage (`sloshplan.stages.export.plan_report`);
this module covers the exit-3 case (why, which stage, solver status, verification numbers) with
the same blocks, so a reader parses both the same way.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Mapping

from sloshplan.jit import COMPILE_WAIT_ENV, is_native_build
from sloshplan.stages.export import (atomic_outdir, jsonable, law_summary, stages_summary,
                                     verification_summary, write_json)

logger = logging.getLogger(__name__)


def failure_report(result: Any, *, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Why no plan was exported: the error, the stage that raised it, and what is known."""
    exc = result.error
    details = {k: v for k, v in (exc.details if exc is not None else {}).items()
               if k != "verification" and v is not None}
    ver = result.verification
    report: dict[str, Any] = {
        "scene": getattr(result.scene, "name", None),
        "status": "failed",
        "exit_code": exc.exit_code if exc is not None else 1,
        "why": exc.one_line() if exc is not None else "unknown",
        "failed_stage": result.failed_stage,
        "error": {"type": type(exc).__name__ if exc is not None else None, **jsonable(details)},
        "solver_status": details.get("status"),
        "t_end_s": None,
        "solve_time_s": result.refinement.solve_time_s if result.refinement is not None else None,
        "stages": stages_summary([r.as_dict() for r in result.records]),
        "verify": verification_summary(ver) if ver is not None else None,
        "timing": law_summary(result.timing) if result.timing is not None else None,
    }
    if getattr(result, "planner", None):
        report["planner"] = jsonable(dict(result.planner))
    if result.refinement is not None:
        report["t_end_s"] = result.refinement.law.t_end_s
        report["rounds"] = result.refinement.rounds
        report["history"] = jsonable(result.refinement.history)
        friction = getattr(result.refinement, "friction", None)
        report["friction"] = None if friction is None else jsonable(friction.summary())
    report.update(jsonable(dict(extra or {})))
    return report


def write_report_only(outdir: Path, report: Mapping[str, Any]) -> None:
    """Replace OUTDIR atomically by a folder holding report.json only (no controller files)."""
    with atomic_outdir(Path(outdir)) as tmp:
        write_json(tmp / "report.json", report)


def _joint_rows(result: Any) -> list[tuple[str, str]]:
    """What the plan asks of the arm (the joints record's `motion`, robot scenes after refine)."""
    rec = result.record("joints") if hasattr(result, "record") else None
    m = (rec.diagnostics.get("motion") if rec is not None else None) or {}
    if "qd_ratio_max" not in m or "sigma_min_min" not in m:
        return []
    return [("joint speed peak", f"{100 * m['qd_ratio_max']:.0f} % of its limit ({m['qd_ratio_max_joint']}, "
                                 f"t = {m['qd_ratio_max_t_s']:.2f} s)"),
            ("Jacobian sigma_min", f"{m['sigma_min_min']:.3g} at s = {m['sigma_min_s']:.2f}, "
                                   f"t = {m['sigma_min_t_s']:.2f} s"),
            ("binding joint limits", ", ".join(m.get("binding_limits") or ()) or "none")]


VM_REASONS = {
    "slots": "; other compiles held every compile slot for the time the run could wait",
    "memory": "; its C compile needs more memory than the machine has available (not started)",
    "size": "; its C is too large to compile (jit.COMPILE_MAX_KB; not started)",
    "wait": (f"; its C compile goes on in the background while this run solves (later runs of this shape load it; "
             f"{COMPILE_WAIT_ENV} sets how long a run waits for one)"),
    "second": "; an earlier compile of this run goes on in the background (later runs load it)",
    "budget": "; its C compile did not fit the run's time budget and goes on in the background",
    "no compiler": "; no C compiler",
    "failed": "; its C compile failed (see the log)",
}
"""Why an OCP ran on the virtual machine, by the compile's reason (jit.NOT_COMPILED_REASONS)."""


def summary_rows(result: Any) -> list[tuple[str, str]]:
    """(label, value) rows for the end-of-run table."""
    rows: list[tuple[str, str]] = [("scene", str(getattr(result.scene, "name", "?")))]
    if result.timing is not None:
        rows.append(("kinematic bound (toppra)", f"{result.timing.t_end_s:.4f} s"))
    if result.refinement is not None:
        ref = result.refinement
        rows.append(("t_end", f"{ref.law.t_end_s:.4f} s"))
        rows.append(("OCP solve time", f"{ref.solve_time_s:.3f} s ({ref.rounds} round(s))"))
        build = getattr(ref, "build", None) or {}
        if build.get("ocp_build"):
            how = {"compiled": "compiled to C for a new problem shape (once; later runs of this shape load it)",
                   "loaded": "loaded (compiled by an earlier run)", "in memory": "in memory",
                   "virtual machine": "CasADi virtual machine (not compiled)"}.get(build["ocp_build"], build["ocp_build"])
            if build["ocp_build"] in ("loaded", "in memory") and is_native_build(build.get("ocp_library")):
                how = f"{build['ocp_build']}: the build for this CPU (made by sloshplan prepare)"
            if build["ocp_build"] == "in memory" and build.get("ocp_virtual_machine"):
                how = "in memory, on the CasADi virtual machine (not compiled)"
            if build.get("ocp_virtual_machine"):
                how += VM_REASONS.get(build.get("ocp_jit_reason") or "", "")
            rows.append(("OCP problem", f"{how}, {build.get('ocp_build_wall_s', 0.0):.2f} s"))
    rows += _joint_rows(result)
    if getattr(result, "planner", None):
        pl = result.planner
        rows.append(("planner", f"kept {pl['kept']}: {pl['why']}"))
        if getattr(result, "p2p", None) is not None:
            rows.append(("t_end (point-to-point)", f"{result.p2p.motion.t_end_s:.4f} s "
                                                   f"(solve {result.p2p.solve_time_s:.3f} s, {result.p2p.rounds} round(s))"))
    ver = result.verification
    if ver is not None:
        res_lim = ver.residual_limit_m * 1e3
        for c in ver.containers:
            mark = "ok" if c.passed else "FAIL"
            rows.append((f"container {c.index} peak / residual",
                         f"{c.eta_max_m * 1e3:.2f} / {c.eta_residual_max_m * 1e3:.2f} mm "
                         f"(limits {ver.eta_limit_m * 1e3:.1f} / {res_lim:.1f}) {mark}"))
    friction = getattr(result.refinement, "friction", None)
    if friction is not None:
        row = friction.worst_row
        worst = max(friction.containers, key=lambda c: c.ratio_max[row])
        rows.append(("friction worst ratio", f"{friction.worst_ratio:.4f} {row.replace('_', '-')} (container "
                                             f"{worst.index}, t = {worst.t_max_s[row]:.3f} s) "
                                             f"{'ok' if friction.passed else 'FAIL'}"))
    if result.refinement is not None:
        for name, b in ((result.refinement.baselines or {}).get("baselines") or {}).items():
            lo, hi = b.get("gamma_min_percent"), b.get("gamma_max_percent")
            if isinstance(lo, (int, float)) and isinstance(hi, (int, float)):
                rows.append((f"peak cut vs {name}", f"{lo:.0f} to {hi:.0f} % (same duration, eq. 5.9)"))
    total = sum(r.wall_s for r in result.records)
    rows.append(("pipeline wall time", f"{total:.2f} s"))
    if result.error is not None:
        rows.append(("result", f"NO PLAN ({result.failed_stage}): {result.error.one_line()}"))
    if result.outdir is not None:
        rows.append(("output folder", str(result.outdir)))
    return rows
