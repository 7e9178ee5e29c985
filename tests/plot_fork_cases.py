"""The forking cases of tests/test_plots.py, run in a fresh interpreter (`python plot_fork_cases.py
CASE FOLDER`): PlotJob forks only in a single-threaded process, and the pytest process may hold
other tests' threads. Exits 0 when the case's assertions hold."""

from __future__ import annotations

import os
import sys
from dataclasses import replace
from pathlib import Path

from export_fixtures import make_plan
from sloshplan.stages import export as export_mod
from sloshplan.stages import plots
from sloshplan.stages.export import ExportOptions, export_plan, joint_samples, time_grid


def plan_and_joints():
    plan = make_plan(options=ExportOptions(mcap=False))
    plan = replace(plan, baselines={"model": "NL", "baselines": {  # stages.baseline's layout
        "modified_trapezoid": {"eta_max_m": [0.02, 0.021, 0.022]}, "ruckig": {"eta_max_m": [0.018] * 3}}})
    return plan, joint_samples(plan, time_grid(plan.t_end_s, plan.options.rate_hz))


def reaped(pid: int) -> bool:
    try:
        os.waitpid(pid, os.WNOHANG)
    except ChildProcessError:
        return True
    return False


def same_files(folder: Path) -> None:
    """The figures a forked child drew are the ones drawn here, byte for byte, in report order."""
    plan, js = plan_and_joints()
    here = plots.write_plots(folder / "here", plan, js)
    job = plots.PlotJob(folder / "forked", plan, js)
    pid = job.pid
    assert pid is not None, "PlotJob did not fork"
    names = job.finish()
    assert names == here and len(names) == 5, (names, here)
    for name in names:
        assert (folder / "forked" / name).read_bytes() == (folder / "here" / name).read_bytes(), name
    assert job.pid is None and reaped(pid)


def child_error(folder: Path) -> None:
    """An error in the child's figures is a RuntimeError of finish(), with the child's message."""
    plan, js = plan_and_joints()

    def broken(*args, **kwargs):
        raise ValueError("no axes today")

    plots._sloshing = broken  # the first figure: the child's share
    with plots.PlotJob(folder / "p", plan, js) as job:
        pid = job.pid
        assert pid is not None, "PlotJob did not fork"
        try:
            job.finish()
        except RuntimeError as exc:
            assert "ValueError: no axes today" in str(exc), exc
        else:
            raise AssertionError("finish() did not raise")
    assert reaped(pid)


def failed_export(folder: Path) -> None:
    """An export that fails while the child draws stops and reaps the child and writes nothing."""
    jobs = []
    start = export_mod._plot_job

    def spy(*args):
        jobs.append(start(*args))
        return jobs[-1]

    def boom(*args, **kwargs):
        raise OSError("disk full")

    export_mod._plot_job = spy
    export_mod.write_tray_csv = boom  # the first file, while the child draws
    try:
        export_plan(folder / "o", make_plan(options=ExportOptions(mcap=False)))
    except OSError as exc:
        assert "disk full" in str(exc)
    else:
        raise AssertionError("the export did not fail")
    assert len(jobs) == 1 and jobs[0].pid is None
    assert list(folder.iterdir()) == [], list(folder.iterdir())  # no OUTDIR, no temporary folder


CASES = {"same_files": same_files, "child_error": child_error, "failed_export": failed_export}

if __name__ == "__main__":
    os.environ[plots.FORK_ENV] = "1"
    CASES[sys.argv[1]](Path(sys.argv[2]))
