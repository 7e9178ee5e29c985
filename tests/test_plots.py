"""The figures drawn partly in a forked child (stages/plots.PlotJob) against the same figures drawn
in this process: the same files, errors brought back, no child left behind."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from plot_fork_cases import CASES, plan_and_joints
from sloshplan.stages import plots

HERE = Path(__file__).resolve().parent
CASE_TIMEOUT_S = 120.0


@pytest.mark.parametrize("case", sorted(CASES))
def test_forked_figures_in_a_fresh_process(tmp_path, case):
    """plot_fork_cases.py: the same files as drawn here (same_files), the child's error raised by
    finish (child_error), a failed export reaps the child and writes nothing (failed_export)."""
    if not sys.platform.startswith("linux"):
        pytest.skip("PlotJob forks on Linux only")
    folder = tmp_path / "case"
    folder.mkdir()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, str(HERE / "plot_fork_cases.py"), case, str(folder)], env=env,
                          capture_output=True, text=True, timeout=CASE_TIMEOUT_S)
    assert proc.returncode == 0, proc.stderr[-3000:]


def test_the_switch_or_another_thread_keeps_every_figure_in_this_process(tmp_path, monkeypatch):
    plan, js = plan_and_joints()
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
    if not sys.platform.startswith("linux"):
        pytest.skip("PlotJob forks on Linux only")
    monkeypatch.setenv(plots.FORK_ENV, "1")
    code = _VICTIM.format(tests=str(HERE), out=str(tmp_path / "p"))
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
