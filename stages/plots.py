"""PNG figures of a verified plan, like the thesis' (matplotlib's Agg canvas, imported here only).

- `sloshing_height.png`: eta of every container vs time, the limit, the residual limit and the stop
- `motion_law.png`: s, sd, sdd vs time
- `joint_velocities.png`: |qd_j| / qd_max_j vs time (robot plans only)
- `path_3d.png`: the path with the tray and its containers at a few instants
- `baselines.png`: peak height per container of the plan vs the baseline laws (if any)
- `friction.png`: the four friction ratios (demand / capacity, worst container) vs time, the
  limit 1 and each row's worst point (plans with loosely placed containers)

The export draws them with `PlotJob`: a forked child draws most of them while the exporting
process writes its other files (Linux, single-threaded processes; SLOSHPLAN_PLOT_FORK=0 keeps
them in one process); `write_plots` draws them all here.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import logging
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from sloshplan import budget, switches
from sloshplan.stages.artifacts import PathMotion
from sloshplan.stages.slosh import FRICTION_ROWS

logger = logging.getLogger(__name__)

DPI = 110
TRAY_INSTANTS = 6
"""Tray drawn at this many instants in path_3d.png."""


class _Figures:
    """Figures drawn on the Agg canvas directly: pyplot's global state is never touched."""

    def __init__(self) -> None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self._figure, self._canvas = Figure, FigureCanvasAgg

    def figure(self, figsize: tuple[float, float]) -> Any:
        fig = self._figure(figsize=figsize)
        self._canvas(fig)
        return fig

    def subplots(self, *args: Any, figsize: tuple[float, float], **kwargs: Any) -> tuple[Any, Any]:
        fig = self.figure(figsize)
        return fig, fig.subplots(*args, **kwargs)


def _save(fig: Any, path: Path) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    return path.name


def _sloshing(plt: Any, plan: Any, out: Path) -> str:
    v = plan.verification
    fig, ax = plt.subplots(figsize=(9.5, 4.5))
    t = np.asarray(v.t_s)
    for i, c in enumerate(v.containers):
        ax.plot(t, np.asarray(v.eta_m[:, i]) * 1e3, lw=1.0, label=f"container {c.index}")
    ax.axhline(v.eta_limit_m * 1e3, color="k", ls="--", lw=1.0, label="limit")
    ax.hlines(v.residual_limit_m * 1e3, v.t_end_s, t[-1] if t.size else v.t_end_s, colors="k", ls=":",
              lw=1.0, label="residual limit")
    ax.axvline(v.t_end_s, color="k", ls="-.", lw=1.0, label=f"stop t = {v.t_end_s:.3f} s")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("sloshing height eta (mm)")
    ax.set_title(f"{plan.scene_name}: {v.model} check, peak {v.eta_max_m * 1e3:.2f} mm")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(alpha=0.3)
    return _save(fig, out / "sloshing_height.png")


def _law(plt: Any, plan: Any, out: Path) -> str:
    if plan.tray_motion is not None:
        return _speed(plt, plan, out)
    t = np.linspace(0.0, plan.law.t_end_s, 600)
    fig, axes = plt.subplots(3, 1, figsize=(7, 6), sharex=True)
    for order, (ax, label) in enumerate(zip(axes, ["s", "sd (1/s)", "sdd (1/s^2)"])):
        ax.plot(t, plan.law.evaluate(t, order), lw=1.2)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].set_title(f"motion law s(t) ({plan.law.source}), t_end = {plan.law.t_end_s:.3f} s")
    axes[-1].set_xlabel("t (s)")
    return _save(fig, out / "motion_law.png")


def _speed(plt: Any, plan: Any, out: Path) -> str:
    """A point-to-point plan has no s(t): tray speed, acceleration and yaw rate against the spline plan's."""
    fig, axes = plt.subplots(3, 1, figsize=(7, 6), sharex=True)
    spline = PathMotion(plan.path, plan.law)
    for motion, label in ((plan.tray_motion, "optimized"), (spline, "spline plan")):
        t = np.linspace(0.0, motion.t_end_s, 600)
        st = motion.state(t)
        for ax, y in zip(axes, (np.linalg.norm(st.rd_m_s, axis=1), np.linalg.norm(st.rdd_m_s2, axis=1), st.thd_rad_s)):
            ax.plot(t, y, lw=1.2, label=label)
    for ax, name in zip(axes, ("|rd| (m/s)", "|rdd| (m/s^2)", "thd (rad/s)")):
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[0].set_title(f"point-to-point: t_end {plan.t_end_s:.3f} s (spline plan {plan.law.t_end_s:.3f} s)")
    axes[-1].set_xlabel("t (s)")
    return _save(fig, out / "motion_law.png")


def _volumes3d(ax: Any, plan: Any) -> None:
    """The way-volumes as wire spheres or boxes."""
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 13), np.linspace(0, np.pi, 7))
    for centre, size in plan.volumes:
        c = np.asarray(centre, dtype=float)
        if isinstance(size, (int, float)):
            ax.plot_wireframe(c[0] + size * np.cos(u) * np.sin(v), c[1] + size * np.sin(u) * np.sin(v),
                              c[2] + size * np.cos(v), color="C2", lw=0.4, alpha=0.6)
            continue
        h = np.asarray(size, dtype=float)
        for dx, dy in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
            ax.plot([c[0] + dx * h[0]] * 2, [c[1] + dy * h[1]] * 2, [c[2] - h[2], c[2] + h[2]], color="C2", lw=0.5)
        for dz in (-1, 1):
            sq = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]]) * h[:2] + c[:2]
            ax.plot(sq[:, 0], sq[:, 1], np.full(5, c[2] + dz * h[2]), color="C2", lw=0.5)


def _joints(plt: Any, plan: Any, js: Any, out: Path) -> str:
    vmax = np.asarray(plan.robot_path.qd_max_rad_s)
    fig, ax = plt.subplots(figsize=(8, 4))
    for j, name in enumerate(plan.joint_names):
        ax.plot(js.t_s, np.abs(js.qd_rad_s[:, j]) / vmax[j], lw=1.0, label=name)
    ax.axhline(1.0, color="k", ls="--", lw=1.0, label="limit")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("|qd| / qd_max")
    ax.set_title("normalized joint velocities")
    ax.legend(fontsize=7, ncol=3)
    ax.grid(alpha=0.3)
    return _save(fig, out / "joint_velocities.png")


def _path3d(plt: Any, plan: Any, out: Path) -> str:
    fig = plt.figure((7, 6))
    ax = fig.add_subplot(projection="3d")
    s = np.linspace(0.0, 1.0, 300)
    r = plan.path.position_m(s)
    ax.plot(r[:, 0], r[:, 1], r[:, 2], lw=1.5, label="path r(s)")
    if plan.tray_motion is not None:
        ro = plan.tray_motion.state(np.linspace(0.0, plan.t_end_s, 300)).r_m
        ax.plot(ro[:, 0], ro[:, 1], ro[:, 2], lw=1.5, color="C3", label="optimized path")
        _volumes3d(ax, plan)
        ax.legend(fontsize=7)
    offsets = np.asarray(plan.tray.offsets_m)
    ext = np.max(np.abs(offsets), axis=0) + (plan.container.radius_m if plan.container else 0.03)
    corners = np.array([[-ext[0], -ext[1]], [ext[0], -ext[1]], [ext[0], ext[1]], [-ext[0], ext[1]],
                        [-ext[0], -ext[1]]])
    t = np.linspace(0.0, plan.t_end_s, TRAY_INSTANTS)
    st = plan.motion.state(t)
    for k in range(t.size):
        c, sn = np.cos(st.theta_rad[k]), np.sin(st.theta_rad[k])
        rot = np.array([[c, -sn], [sn, c]])
        rim = corners @ rot.T + st.r_m[k, :2]
        ax.plot(rim[:, 0], rim[:, 1], np.full(rim.shape[0], st.r_m[k, 2]), color="0.4", lw=0.8)
        pts = offsets @ rot.T + st.r_m[k, :2]
        ax.scatter(pts[:, 0], pts[:, 1], np.full(pts.shape[0], st.r_m[k, 2]), s=8, color="C1")
    # Equal scale on the three axes, so the tray keeps its shape.
    pts_all = np.vstack([r, st.r_m + np.r_[ext, 0.0], st.r_m - np.r_[ext, 0.0]])
    centre = 0.5 * (pts_all.max(axis=0) + pts_all.min(axis=0))
    half = 0.5 * float(np.max(pts_all.max(axis=0) - pts_all.min(axis=0)))
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title(f"path ({plan.path.length_m:.3f} m) and tray at {TRAY_INSTANTS} instants"
                 + (" (optimized motion)" if plan.tray_motion is not None else ""))
    return _save(fig, out / "path_3d.png")


def _baseline_peaks(baselines: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Per-container peak heights (m) of each baseline that carries them."""
    out: dict[str, np.ndarray] = {}
    nested = baselines.get("baselines") if isinstance(baselines, Mapping) else None
    if isinstance(nested, Mapping):  # stages.baseline.baseline_comparison's layout
        return _baseline_peaks(nested)
    for name, b in baselines.items():
        ver = getattr(b, "verification", None) or (b.get("verification") if isinstance(b, Mapping) else None)
        if ver is None and hasattr(b, "containers"):
            ver = b
        if ver is not None and hasattr(ver, "containers"):
            out[name] = np.array([c.eta_max_m for c in ver.containers])
            continue
        if isinstance(b, Mapping):
            for key in ("eta_max_m", "eta_max_per_container_m", "peaks_m"):
                val = b.get(key)
                if isinstance(val, (list, tuple, np.ndarray)) and len(val) > 0:
                    out[name] = np.asarray(val, dtype=float)
                    break
    return out


def _baselines(plt: Any, plan: Any, out: Path) -> str | None:
    peaks = _baseline_peaks(plan.baselines)
    if not peaks:
        return None
    v = plan.verification
    ours = np.array([c.eta_max_m for c in v.containers])
    series = {f"plan ({plan.law.source})": ours, **{k: p for k, p in peaks.items() if p.size == ours.size}}
    if len(series) < 2:
        return None
    fig, ax = plt.subplots(figsize=(9.5, 4))
    width = 0.8 / len(series)
    idx = np.arange(ours.size)
    for k, (name, p) in enumerate(series.items()):
        ax.bar(idx + k * width, p * 1e3, width, label=name)
    ax.axhline(v.eta_limit_m * 1e3, color="k", ls="--", lw=1.0, label="limit")
    ax.set_xticks(idx + 0.4 - width / 2, [str(c.index) for c in v.containers])
    ax.set_xlabel("container")
    ax.set_ylabel("peak eta (mm)")
    ax.set_title("peak sloshing: plan vs baseline laws of equal duration")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # outside: never over a bar
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, out / "baselines.png")


def _friction(plt: Any, plan: Any, out: Path) -> str | None:
    check = getattr(plan, "friction", None)
    if check is None:
        return None
    t = np.asarray(check.t_s)
    ratios = np.asarray(check.ratios)  # (k, n, rows)
    fig, ax = plt.subplots(figsize=(9.5, 4.5))
    for j, row in enumerate(FRICTION_ROWS):
        worst = ratios[:, :, j].max(axis=1)
        best = max(check.containers, key=lambda c: c.ratio_max[row])
        # each row's worst point in the legend, not beside it: worst points fall together (matrix_arc
        # at mu 0.002: non-lift's and non-tip's, both near 0 late in the move, labels overlapping)
        line, = ax.plot(t, worst, lw=1.0, label=f"{row.replace('_', '-')}: {best.ratio_max[row]:.4f} "
                                                f"(container {best.index}, t = {best.t_max_s[row]:.3f} s)")
        ax.plot([best.t_max_s[row]], [best.ratio_max[row]], "o", ms=4, color=line.get_color())
    ax.axhline(1.0, color="k", ls="--", lw=1.0, label="limit")
    ax.set_ylim(0.0, max(1.1, min(float(check.worst_ratio) * 1.05, 10.0)))
    ax.set_xlabel("t (s)")
    ax.set_ylabel("demand / capacity (worst container)")
    ax.set_title(f"{plan.scene_name}: friction check at {check.sample_hz:g} Hz, worst "
                 f"{check.worst_row.replace('_', '-')} {check.worst_ratio:.4f}")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(alpha=0.3)
    return _save(fig, out / "friction.png")


Job = Callable[[_Figures, Path], "str | None"]
"""One figure: drawn on the canvas factory into the folder; its file name (None: nothing to draw)."""


def figure_jobs(plan: Any, js: Any = None) -> list[Job]:
    """The plan's figures in their report order (sloshing, law, path; joints, baselines and
    friction where the plan has them)."""
    jobs: list[Job] = [lambda plt, out: _sloshing(plt, plan, out), lambda plt, out: _law(plt, plan, out),
                       lambda plt, out: _path3d(plt, plan, out)]
    if js is not None and plan.robot_path is not None:
        jobs.append(lambda plt, out: _joints(plt, plan, js, out))
    if plan.tray_motion is None:  # same-duration laws of the spline plan
        jobs.append(lambda plt, out: _baselines(plt, plan, out))
    jobs.append(lambda plt, out: _friction(plt, plan, out))
    return jobs


def _render(jobs: Sequence[Job], outdir: Path) -> list[str]:
    plt = _Figures()
    return [name for name in (job(plt, outdir) for job in jobs) if name]


def write_plots(outdir: Path, plan: Any, js: Any = None) -> list[str]:
    """Write the figures into `outdir` (created), in this process; return their file names."""
    outdir.mkdir(parents=True, exist_ok=True)
    return _render(figure_jobs(plan, js), outdir)


FORK_ENV = switches.PLOT_FORK_ENV
"""0: draw every figure in the exporting process (default: a forked child draws CHILD_SHARE)."""
CHILD_SHARE = 2 / 3
"""The share of the figures a forked child draws while the exporting process writes the other
files and then draws the rest. A figure takes 0.14-0.38 s to draw, the CSV, controller and MCAP
files 0.4-0.6 s. export_plan, same process, alternating: matrix_arc (six figures) 2.37-2.75 ->
1.45-1.75 s over three runs each, experiment_1a (five) median of six 1.62 -> 1.13 s; the PNG files
are the same bytes."""
WAIT_POLL_S = 0.005


def _can_fork(n_jobs: int) -> bool:
    """Fork only where it is safe and worth it: Linux, one thread (a child of a threaded process
    may inherit a lock another thread holds), two figures or more, not switched off."""
    return (n_jobs >= 2 and sys.platform.startswith("linux") and threading.active_count() == 1
            and switches.switch(FORK_ENV) == "on")


PR_SET_PDEATHSIG = 1
"""Linux prctl(2): the signal this process gets when its parent dies."""


def _die_with(parent_pid: int) -> None:  # pragma: no cover - runs in the child
    """Be killed with the exporting process (a killed run leaves nobody drawing into its partial
    folder, nor holding that folder's lock, which the child inherited); exit now if it is gone."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent_pid:
        os._exit(1)


def _child(jobs: Sequence[Job], outdir: Path, fd: int, parent_pid: int) -> None:  # pragma: no cover - the child
    """Draw `jobs` and report through `fd`: the names as JSON (exit 0) or the error (exit 1)."""
    code = 1
    _die_with(parent_pid)
    try:
        message = json.dumps(_render(jobs, outdir)).encode()
        code = 0
    except BaseException as exc:  # noqa: BLE001 - everything goes back to the parent
        message = f"{type(exc).__name__}: {exc}".encode()[:4000]
    finally:
        try:
            os.write(fd, message)
        finally:
            os._exit(code)


class PlotJob:
    """The plan's figures drawn into `outdir` while the caller writes its other files: a forked
    child draws the larger share (`CHILD_SHARE`) at once, `finish()` draws the rest here, waits
    for the child (within the run's time budget) and returns every file name in report order.
    As a context manager, leaving the block without `finish()` stops and reaps the child. Where
    forking is not safe (`_can_fork`), `finish()` draws them all here."""

    def __init__(self, outdir: Path, plan: Any, js: Any = None) -> None:
        outdir.mkdir(parents=True, exist_ok=True)
        self._outdir = outdir
        jobs = figure_jobs(plan, js)
        cut = math.ceil(CHILD_SHARE * len(jobs)) if _can_fork(len(jobs)) else 0
        self._mine = jobs[cut:]
        self.pid: int | None = None
        self._fd: int | None = None
        if cut:
            read_fd, write_fd = os.pipe()
            parent_pid = os.getpid()
            pid = os.fork()
            if pid == 0:  # pragma: no cover - the child
                os.close(read_fd)
                _child(jobs[:cut], outdir, write_fd, parent_pid)
            os.close(write_fd)
            self.pid, self._fd = pid, read_fd

    def __enter__(self) -> "PlotJob":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.cancel()

    def finish(self) -> list[str]:
        """Draw this process's share, wait for the child's; every file name, in report order.
        Raises RuntimeError with the child's error, BudgetError when the run's time is up."""
        mine = _render(self._mine, self._outdir)
        return self._wait() + mine

    def _wait(self) -> list[str]:
        if self.pid is None:
            return []
        while True:
            done, status = os.waitpid(self.pid, os.WNOHANG)
            if done:
                break
            budget.check_time("the plots")
            time.sleep(WAIT_POLL_S)
        self.pid = None
        message = self._read()
        if os.waitstatus_to_exitcode(status) != 0:
            raise RuntimeError(f"drawing the plots failed: {message.decode(errors='replace') or 'no message'}")
        return list(json.loads(message))

    def _read(self) -> bytes:
        chunks = []
        while chunk := os.read(self._fd, 65536):
            chunks.append(chunk)
        os.close(self._fd)
        self._fd = None
        return b"".join(chunks)

    def cancel(self) -> None:
        """Stop the child if it still runs, and reap it (nothing to do after `finish()`)."""
        if self.pid is not None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, signal.SIGKILL)
            os.waitpid(self.pid, 0)
            self.pid = None
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
