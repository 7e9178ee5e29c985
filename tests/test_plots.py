"""The figures drawn partly in a forked child (stages/plots.PlotJob) against the same figures drawn
in this process: the same files, errors brought back, no child left behind."""

from __future__ import annotations

import os
import threading
from dataclasses import replace

import pytest

from export_fixtures import make_plan
from sloshplan.stages import export as export_mod
from sloshplan.stages import plots
from sloshplan.stages.export import ExportOptions, export_plan, joint_samples, time_grid


def _plan_and_joints():
    plan = make_plan(options=ExportOptions(mcap=False))
    plan = replace(plan, baselines={"model": "NL", "baselines": {  # stages.baseline's layout
        "modified_trapezoid": {"eta_max_m": [0.02, 0.021, 0.022]}, "ruckig": {"eta_max_m": [0.018] * 3}}})
    return plan, joint_samples(plan, time_grid(plan.t_end_s, plan.options.rate_hz))


def _forking(monkeypatch):
    monkeypatch.setenv(plots.FORK_ENV, "1")
    if threading.active_count() != 1:
        pytest.skip("other threads run in this test process: PlotJob draws in it")


def _reaped(pid: int) -> bool:
    try:
        os.waitpid(pid, os.WNOHANG)
    except ChildProcessError:
        return True
    return False


def test_figures_drawn_by_a_forked_child_are_the_ones_drawn_here(tmp_path, monkeypatch):
    _forking(monkeypatch)
    plan, js = _plan_and_joints()
    here = plots.write_plots(tmp_path / "here", plan, js)
    job = plots.PlotJob(tmp_path / "forked", plan, js)
    pid = job.pid
    assert pid is not None  # the child draws its share meanwhile
    names = job.finish()
    assert names == here  # report order
    assert len(names) == 5
    for name in names:
        assert (tmp_path / "forked" / name).read_bytes() == (tmp_path / "here" / name).read_bytes()
    assert job.pid is None and _reaped(pid)


def test_an_error_in_the_child_is_an_error_of_finish(tmp_path, monkeypatch):
    _forking(monkeypatch)
    plan, js = _plan_and_joints()

    def broken(*args, **kwargs):
        raise ValueError("no axes today")

    monkeypatch.setattr(plots, "_sloshing", broken)  # the first figure: the child's share
    with plots.PlotJob(tmp_path / "p", plan, js) as job:
        pid = job.pid
        assert pid is not None
        with pytest.raises(RuntimeError, match="ValueError: no axes today"):
            job.finish()
    assert _reaped(pid)


def test_a_failed_export_stops_and_reaps_the_child_and_writes_nothing(tmp_path, monkeypatch):
    _forking(monkeypatch)
    jobs = []
    start = export_mod._plot_job

    def spy(*args):
        jobs.append(start(*args))
        return jobs[-1]

    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(export_mod, "_plot_job", spy)
    monkeypatch.setattr(export_mod, "write_tray_csv", boom)  # the first file, while the child draws
    with pytest.raises(RuntimeError, match="disk full"):
        export_plan(tmp_path / "o", make_plan(options=ExportOptions(mcap=False)))
    assert len(jobs) == 1 and jobs[0].pid is None
    assert list(tmp_path.iterdir()) == []  # no OUTDIR, no temporary folder


def test_the_switch_or_another_thread_keeps_every_figure_in_this_process(tmp_path, monkeypatch):
    plan, js = _plan_and_joints()
    monkeypatch.setenv(plots.FORK_ENV, "0")
    job = plots.PlotJob(tmp_path / "off", plan, js)
    assert job.pid is None and len(job.finish()) == 5
    monkeypatch.setenv(plots.FORK_ENV, "1")
    release = threading.Event()
    other = threading.Thread(target=release.wait)
    other.start()
    try:
        job = plots.PlotJob(tmp_path / "threaded", plan, js)
        assert job.pid is None and len(job.finish()) == 5
    finally:
        release.set()
        other.join()


KILLED_CHILD_GONE_S = 10.0
"""A forked child is gone (or a zombie) this soon after its exporting process is killed."""

_VICTIM = """
import sys, time
sys.path.insert(0, {tests!r})
from export_fixtures import make_plan
from sloshplan.stages import plots
def slow(*args, **kwargs):
    time.sleep(120)
plots._sloshing = slow
job = plots.PlotJob(__import__("pathlib").Path({out!r}), make_plan())
print(job.pid, flush=True)
time.sleep(120)
"""


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def test_a_killed_exporting_process_takes_its_drawing_child_with_it(tmp_path, monkeypatch):
    """SIGKILL of the exporting process (a killed run): its child, stuck in a figure, dies too."""
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    if not sys.platform.startswith("linux"):
        pytest.skip("PlotJob forks on Linux only")
    monkeypatch.setenv(plots.FORK_ENV, "1")
    code = _VICTIM.format(tests=str(Path(__file__).resolve().parent), out=str(tmp_path / "p"))
    victim = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        child = int(victim.stdout.readline())
        assert not _gone(child)
        victim.send_signal(signal.SIGKILL)
        victim.wait(timeout=30)
        deadline = time.monotonic() + KILLED_CHILD_GONE_S
        while not _gone(child) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert _gone(child)
    finally:
        victim.kill()
        victim.wait()
