"""`sloshplan batch`: plan many scene files into OUTDIR/<scene name>/ and summarize them.

The client (this process) reads every scene file, validates it, and decides what to plan (a
folder that already holds a complete plan of the same file content is skipped unless `force`).
Each scene then travels as plain data (`SceneJob`: the file's bytes and names) to a worker of a
`pipeline.runner.Runner` (local processes or Dask), which plans it exactly as `sloshplan run`
does (`pipeline.run.plan_scene_and_export`) into a private temporary folder and returns the
folder's files as bytes. The client writes them into OUTDIR/<scene name>/ atomically, so workers
need no shared file system. One bad or infeasible scene is a summary row, never the end of the
batch. OUTDIR/summary.csv and OUTDIR/summary.md list every scene; `batch_exit_code` is the
command's exit code.
"""

from __future__ import annotations

import contextlib
import csv
import faulthandler
import functools
import hashlib
import io
import json
import logging
import math
import statistics
import tempfile
import time
from concurrent.futures import Future, as_completed, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any, Callable, Iterable, Mapping, Protocol, Sequence

from sloshplan.errors import SceneError, SloshplanError
from sloshplan.inputs import decode_text
from sloshplan.outputs import write_file_atomic

logger = logging.getLogger(__name__)

SUMMARY_COLUMNS = ("scene", "file", "status", "exit_code", "t_end_s", "solve_time_s", "wall_s",
                   "eta_max_m", "message")
"""summary.csv's header (CONTRACT.md)."""
SUMMARY_FILES = ("summary.csv", "summary.md")
SCENE_SUFFIXES = (".yaml", ".yml")
"""Files a folder argument contributes (not recursive)."""

PLANNED, SKIPPED, NO_PLAN, BAD_INPUT, ERROR, NOT_RUN = (
    "planned", "skipped", "no plan", "bad input", "error", "not run")
STATUSES = (PLANNED, SKIPPED, NO_PLAN, BAD_INPUT, ERROR, NOT_RUN)
"""Row statuses: planned now; skipped (already planned from the same content); no plan meets the
limits (exit 3); bad input (exit 2); error (a bug or a lost worker, exit 1); not run (interrupted)."""
OK_STATUSES = (PLANNED, SKIPPED)
WATCHDOG_FACTOR = 2.0
WATCHDOG_GRACE_S = 60.0
"""A local worker process still on its scene WATCHDOG_FACTOR x its budget.max_run_s +
WATCHDOG_GRACE_S after it started is ended by a watchdog thread (faulthandler: the worker's Python
stacks go to its stderr, then it exits). The budget's checks, its backstop timer and the solve
limits end every run within its budget (a compile goes on in the background); the watchdog is
for the one they would miss, a native library that never returns, which would hang the batch.
The pool then breaks, and that scene is planned again alone and ends as an error row."""


@dataclass(frozen=True)
class SceneJob:
    """One scene as plain data: the file's bytes, how the user named it, where its output goes."""

    index: int
    file: str            # the path as given (names it in messages and report.json)
    name: str            # the output folder's name (safe form of the scene's `name`)
    data: bytes          # the scene file's content
    sha256: str          # of `data`
    base_dir: str        # the scene file's folder (resolves a relative URDF path on the worker)
    report_outdir: str   # OUTDIR/<name> as report.json should name it
    watchdog_s: float = math.inf  # a local worker still on it after this long ends (`watched`)


@dataclass(frozen=True)
class BatchResult:
    """Every row (input order), the exit code, the wall time (s) and where it ran."""

    rows: tuple[dict[str, Any], ...]
    exit_code: int
    wall_s: float
    label: str
    outdir: Path


class BatchProgress(Protocol):
    """What the batch reports while it runs (a rich bar on a terminal, plain lines otherwise)."""

    def start(self, total: int, to_plan: int, label: str) -> None: ...

    def row(self, row: Mapping[str, Any], counts: Mapping[str, int]) -> None: ...

    def stop(self) -> None: ...


def error_line(exc: SloshplanError) -> str:
    """An error's one line, led by its file and key when the message does not name them."""
    msg = exc.one_line()
    if isinstance(exc, SceneError):
        prefix = [p for p in (exc.file, exc.key) if p and str(p) not in msg]
        msg = ": ".join([*map(str, prefix), msg])
    return msg


def make_row(scene: str, file: str, status: str, exit_code: int, message: str = "", *,
             t_end_s: float | None = None, solve_time_s: float | None = None,
             wall_s: float | None = None, eta_max_m: float | None = None) -> dict[str, Any]:
    """One summary row (SUMMARY_COLUMNS)."""
    return {"scene": scene, "file": file, "status": status, "exit_code": exit_code, "t_end_s": t_end_s,
            "solve_time_s": solve_time_s, "wall_s": wall_s, "eta_max_m": eta_max_m,
            "message": " ".join(str(message).split())}


# ---------------------------------------------------------------------------------------------
# Client side: find, read and sort out the scenes
# ---------------------------------------------------------------------------------------------


def discover_scene_files(paths: Sequence[str | Path]) -> list[Path]:
    """The scene files named by `paths` (files, or folders' *.yaml / *.yml, sorted), each once.
    A folder's entry that is not a regular file (a dangling link, a FIFO) is kept, so that it
    becomes a bad-input row naming it instead of being left out without a word.

    Raises SceneError (exit 2) for a path that does not exist or a folder without scene files.
    """
    found: list[Path] = []
    seen: set[Path] = set()
    if not paths:
        raise SceneError("batch: no scene files or folders given", key="SCENE_OR_DIR")
    for p in map(Path, paths):
        if p.is_dir():
            files = sorted(f for f in p.iterdir() if not f.is_dir() and f.suffix.lower() in SCENE_SUFFIXES)
            if not files:
                raise SceneError(f"{p}: no scene files (*.yaml, *.yml) in this folder", file=str(p))
        elif p.exists():  # a file, or a FIFO or device named on purpose: its row says what it is
            files = [p]
        else:
            raise SceneError(f"{p}: no such scene file or folder", file=str(p))
        for f in files:
            key = f.resolve()
            if key not in seen:
                seen.add(key)
                found.append(f)
    return found


def completed_plan(folder: Path, sha256: str) -> dict[str, Any] | None:
    """folder's report.json if it holds a complete, verified plan of content `sha256`, else None."""
    try:
        report = json.loads((folder / "report.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(report, dict) or report.get("scene_sha256") != sha256:
        return None
    if report.get("status") != PLANNED or report.get("exit_code") != 0:
        return None
    if not (report.get("verify") or {}).get("passed"):
        return None
    files = (report.get("export") or {}).get("files") or []
    if not files or not all((folder / f).is_file() for f in files):
        return None
    return report


def _skipped_row(name: str, file: str, report: Mapping[str, Any]) -> dict[str, Any]:
    return make_row(name, file, SKIPPED, 0, "already planned from the same scene file content "
                    "(--force plans it again)", t_end_s=report.get("t_end_s"),
                    solve_time_s=report.get("solve_time_s"), wall_s=0.0,
                    eta_max_m=_eta_max_from_report(report))


def _eta_max_from_report(report: Mapping[str, Any]) -> float | None:
    containers = (report.get("verify") or {}).get("containers") or []
    peaks = [c.get("eta_max_m") for c in containers if isinstance(c.get("eta_max_m"), (int, float))]
    return max(peaks) if peaks else None


def prepare_jobs(files: Sequence[Path], outdir: Path, *,
                 force: bool = False) -> tuple[list[SceneJob], dict[int, dict[str, Any]]]:
    """Jobs for the scenes to plan, and the rows already known (bad input, duplicate, skipped).

    Two files whose scenes share an output folder name: the first one (input order) is planned,
    the later ones are bad-input rows naming the first, so nothing is overwritten silently.
    """
    from sloshplan.pipeline.scene import read_scene_file, scene_from_text
    from sloshplan.stages.export import check_outdir, safe_name

    jobs: list[SceneJob] = []
    rows: dict[int, dict[str, Any]] = {}
    owner: dict[str, str] = {}
    for index, path in enumerate(files):
        file, name = str(path), None
        try:
            data, text = read_scene_file(path)
            scene = scene_from_text(text, file=file)
            name = safe_name(str(scene.name))
            if name in owner:
                raise SceneError(f"{file}: scene name {scene.name!r} gives the output folder {name}/, "
                                 f"already taken by {owner[name]}; give one of them another name",
                                 key="name", file=file)
            if name in SUMMARY_FILES:
                raise SceneError(f"{file}: the scene name {name!r} is the batch summary's file name",
                                 key="name", file=file)
            owner[name] = file
            folder = outdir / name
            check_outdir(folder)
        except SceneError as exc:
            rows[index] = make_row(name or path.stem, file, BAD_INPUT, 2, error_line(exc))
            continue
        except OSError as exc:
            rows[index] = make_row(path.stem, file, BAD_INPUT, 2, f"{file}: cannot read ({exc})")
            continue
        sha = hashlib.sha256(data).hexdigest()
        report = None if force else completed_plan(folder, sha)
        if report is not None:
            rows[index] = _skipped_row(name, file, report)
            continue
        jobs.append(SceneJob(index=index, file=file, name=name, data=data, sha256=sha,
                             base_dir=str(path.resolve().parent), report_outdir=str(folder),
                             watchdog_s=WATCHDOG_FACTOR * float(scene.budget.max_run_s) + WATCHDOG_GRACE_S))
    return jobs, rows


# ---------------------------------------------------------------------------------------------
# Worker side: plain data in, plain data out
# ---------------------------------------------------------------------------------------------


@contextlib.contextmanager
def _watchdog(limit_s: float) -> Any:
    """Inside: this process ends (faulthandler, exit code 1) if still inside after `limit_s`."""
    if not math.isfinite(limit_s):
        yield
        return
    faulthandler.dump_traceback_later(limit_s, exit=True)
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()


def watched(job_fn: Callable[[SceneJob], dict[str, Any]], job: SceneJob) -> dict[str, Any]:
    """`job_fn(job)` under the job's watchdog: for a worker process that runs nothing else (a
    local pool's, a Dask LocalCluster's), never in one that serves other work (a remote Dask
    worker, the client)."""
    with _watchdog(job.watchdog_s):
        return job_fn(job)


def plan_scene_job(job: SceneJob) -> dict[str, Any]:
    """Plan one scene as `sloshplan run` would, in a private temporary folder (runs on a worker).

    Returns {'row': summary row, 'files': {relative path: bytes}} (no files for bad input); the
    row also carries `cpu_s`, this process' CPU time on the scene (not a summary.csv column).
    """
    from sloshplan.pipeline.run import plan_scene_and_export
    from sloshplan.pipeline.scene import scene_from_text

    t0, c0 = time.perf_counter(), time.process_time()
    with tempfile.TemporaryDirectory(prefix="sloshplan-batch-") as tmp:
        out = Path(tmp) / job.name
        try:
            scene = scene_from_text(decode_text(job.data, job.file, what="scene file"), file=job.file)
            result = plan_scene_and_export(scene, out, scene_file=job.file, scene_sha256=job.sha256,
                                           base_dir=Path(job.base_dir), report_outdir=job.report_outdir)
        except SloshplanError as exc:
            status = BAD_INPUT if exc.exit_code == 2 else (NO_PLAN if exc.exit_code == 3 else ERROR)
            row = make_row(job.name, job.file, status, exc.exit_code, error_line(exc),
                           wall_s=time.perf_counter() - t0)
            return {"row": {**row, "cpu_s": time.process_time() - c0}, "files": {}}
        files = _read_tree(out)
    ref, ver = result.refinement, result.verification
    values = {"solve_time_s": ref.solve_time_s if ref is not None else None,
              "eta_max_m": ver.eta_max_m if ver is not None else None,
              "wall_s": time.perf_counter() - t0}
    if result.error is None:
        row = make_row(job.name, job.file, PLANNED, 0, t_end_s=ref.law.t_end_s, **values)
    else:
        stage = f" in stage {result.failed_stage}" if result.failed_stage else ""
        code = result.error.exit_code
        row = make_row(job.name, job.file, NO_PLAN if code == 3 else ERROR, code,
                       f"no plan{stage}: {error_line(result.error)}", **values)
    return {"row": {**row, "cpu_s": time.process_time() - c0}, "files": files}


def _read_tree(root: Path) -> dict[str, bytes]:
    """Every file under `root` as {posix relative path: bytes}."""
    if not root.is_dir():
        return {}
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def write_scene_output(folder: Path, files: Mapping[str, bytes]) -> None:
    """Write a worker's files into `folder` atomically (replacing an earlier sloshplan output)."""
    from sloshplan.stages.export import atomic_outdir

    for rel in files:
        parts = PurePosixPath(rel).parts
        if not parts or PurePosixPath(rel).is_absolute() or ".." in parts:
            raise SceneError(f"a worker returned an unsafe file name {rel!r}", key="OUTDIR")
    with atomic_outdir(folder) as tmp:
        for rel, data in files.items():
            target = tmp.joinpath(*PurePosixPath(rel).parts)
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(data)


# ---------------------------------------------------------------------------------------------
# The batch
# ---------------------------------------------------------------------------------------------


def batch_exit_code(rows: Iterable[Mapping[str, Any]]) -> int:
    """0 every scene planned (now or before); else 1 if any internal error, else 3 if any scene
    has no plan meeting its limits, else 2 (some scenes were bad input)."""
    codes = {int(r["exit_code"]) for r in rows if r["status"] not in OK_STATUSES}
    for code in (1, 3, 2):
        if code in codes:
            return code
    return 1 if codes else 0


def run_scene_batch(paths: Sequence[str | Path], outdir: str | Path, *, workers: int = 2,
                    scheduler: str | None = None, force: bool = False,
                    progress: BatchProgress | None = None,
                    job_fn: Callable[[SceneJob], dict[str, Any]] = plan_scene_job) -> BatchResult:
    """Plan every scene of `paths` into OUTDIR/<scene name>/; write summary.csv and summary.md.

    Raises SceneError (exit 2, nothing planned) when the batch itself is bad input: a missing
    path, OUTDIR not a folder, Dask asked for and unavailable. Per-scene problems are rows.
    """
    from sloshplan.pipeline.runner import check_workers, open_runner

    check_workers(workers)
    outdir = Path(outdir)
    if outdir.exists() and not outdir.is_dir():
        raise SceneError(f"output folder {outdir} exists and is not a folder", key="OUTDIR", file=str(outdir))
    files = discover_scene_files(paths)
    t0 = time.perf_counter()
    jobs, rows = prepare_jobs(files, outdir, force=force)
    label = "nothing to plan"
    try:
        if jobs:
            with open_runner(workers, scheduler, jobs=len(jobs)) as runner:
                label = runner.label
                _run_jobs(runner, jobs, rows, len(files), outdir, progress, job_fn)
        elif progress is not None:
            progress.start(len(files), 0, label)
            _report_known(progress, rows, len(files), 0)
    except KeyboardInterrupt:
        for job in jobs:
            rows.setdefault(job.index, make_row(job.name, job.file, NOT_RUN, 130, "interrupted"))
        _finish(rows, outdir, time.perf_counter() - t0, label)
        raise
    finally:
        if progress is not None:
            progress.stop()
    return _finish(rows, outdir, time.perf_counter() - t0, label)


def _finish(rows: dict[int, dict[str, Any]], outdir: Path, wall_s: float, label: str) -> BatchResult:
    ordered = tuple(rows[i] for i in sorted(rows))
    result = BatchResult(rows=ordered, exit_code=batch_exit_code(ordered), wall_s=wall_s, label=label,
                         outdir=outdir)
    write_summary(result)
    return result


def _counts(rows: Mapping[int, Mapping[str, Any]], total: int, running: int) -> dict[str, int]:
    ok = sum(r["status"] in OK_STATUSES for r in rows.values())
    return {"total": total, "done": len(rows), "ok": ok, "failed": len(rows) - ok, "running": running}


def _report_known(progress: BatchProgress, rows: Mapping[int, dict[str, Any]], total: int, running: int) -> None:
    """Show the rows known before planning (bad input, skipped), counting up."""
    shown: dict[int, dict[str, Any]] = {}
    for index in sorted(rows):
        shown[index] = rows[index]
        progress.row(rows[index], _counts(shown, total, running))


def _run_jobs(runner: Any, jobs: Sequence[SceneJob], rows: dict[int, dict[str, Any]], total: int,
              outdir: Path, progress: BatchProgress | None,
              job_fn: Callable[[SceneJob], dict[str, Any]]) -> None:
    """Submit every job, write each result's folder as it arrives, record its row.

    A local worker process that dies (a crash, the OOM killer) breaks the whole pool: every scene
    it had not finished is then planned again alone, each in a fresh 1-process pool, so only the
    scene that kills its worker again becomes an error row.
    """
    if progress is not None:
        progress.start(total, len(jobs), runner.label)
        _report_known(progress, rows, total, min(runner.slots, len(jobs)))
    fn = functools.partial(watched, job_fn) if runner.own_processes else job_fn
    futures: dict[Future, SceneJob] = {runner.executor.submit(fn, job): job for job in jobs}
    pending = len(futures)
    lost: list[SceneJob] = []
    for fut in as_completed(futures):
        job = futures[fut]
        pending -= 1
        if isinstance(fut.exception(), BrokenProcessPool):
            lost.append(job)
            continue
        rows[job.index] = collect_result(fut, job, outdir)
        if progress is not None:
            progress.row(rows[job.index], _counts(rows, total, min(runner.slots, pending + len(lost))))
    for k, job in enumerate(sorted(lost, key=lambda j: j.index)):
        logger.warning("scene %s: its worker process died; planning it again alone", job.file)
        rows[job.index] = _run_alone(job, outdir, job_fn)
        if progress is not None:
            progress.row(rows[job.index], _counts(rows, total, 1 if k + 1 < len(lost) else 0))


def _run_alone(job: SceneJob, outdir: Path, job_fn: Callable[[SceneJob], dict[str, Any]]) -> dict[str, Any]:
    """One job in a fresh 1-process pool; a second lost worker is an error row."""
    from sloshplan.pipeline.runner import open_runner

    with open_runner(1, None) as runner:
        fut = runner.executor.submit(functools.partial(watched, job_fn), job)
        wait([fut])
    if isinstance(fut.exception(), BrokenProcessPool):
        return make_row(job.name, job.file, ERROR, 1, "internal error: the worker process died planning "
                        "this scene (killed, out of memory, a crash in a native library, or still "
                        f"running after its watchdog's {job.watchdog_s:.0f} s)")
    return collect_result(fut, job, outdir)


def collect_result(fut: Future, job: SceneJob, outdir: Path) -> dict[str, Any]:
    """The row of a finished job, after writing its files (a failed write turns it into an error row)."""
    try:
        out = fut.result()
    except Exception as exc:  # noqa: BLE001 - a lost worker or a bug: one row, not the batch
        logger.warning("scene %s: %s: %s", job.file, type(exc).__name__, exc)
        return make_row(job.name, job.file, ERROR, 1, f"internal error: {type(exc).__name__}: {exc}")
    row = dict(out["row"])
    if out.get("files"):
        try:
            write_scene_output(outdir / job.name, out["files"])
        except SceneError as exc:
            row.update(status=BAD_INPUT, exit_code=2, message=error_line(exc))
        except OSError as exc:
            row.update(status=ERROR, exit_code=1, message=f"cannot write {outdir / job.name}: {exc}")
    return row


# ---------------------------------------------------------------------------------------------
# summary.csv and summary.md
# ---------------------------------------------------------------------------------------------


def _csv_value(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


def summary_csv(rows: Sequence[Mapping[str, Any]]) -> str:
    """summary.csv's text: SUMMARY_COLUMNS, one row per scene, empty cells for unknown values."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(SUMMARY_COLUMNS)
    for r in rows:
        writer.writerow([_csv_value(r.get(c)) for c in SUMMARY_COLUMNS])
    return buf.getvalue()


def _fmt(v: Any, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def status_counts(rows: Sequence[Mapping[str, Any]]) -> dict[str, int]:
    """How many rows have each status (only the statuses that occur)."""
    counts = {s: sum(r["status"] == s for r in rows) for s in STATUSES}
    return {s: n for s, n in counts.items() if n}


def summary_markdown(result: BatchResult) -> str:
    """summary.md's text: the counts, the exit code, and the rows as a table."""
    rows = result.rows
    walls = [r["wall_s"] for r in rows if r["status"] == PLANNED and r["wall_s"] is not None]
    counts = ", ".join(f"{n} {s}" for s, n in status_counts(rows).items()) or "no scenes"
    median = f"; median wall per planned scene {statistics.median(walls):.2f} s" if walls else ""
    lines = [
        "# sloshplan batch", "",
        f"{len(rows)} scene(s): {counts}. Exit code {result.exit_code}.", "",
        f"Ran on {result.label}; batch wall {result.wall_s:.1f} s{median}.", "",
        "| scene | file | status | exit | t_end (s) | OCP (s) | wall (s) | peak eta (mm) | message |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        eta = None if r["eta_max_m"] is None else 1e3 * r["eta_max_m"]
        cells = [r["scene"], r["file"], r["status"], str(r["exit_code"]), _fmt(r["t_end_s"], ".4f"),
                 _fmt(r["solve_time_s"], ".3f"), _fmt(r["wall_s"], ".2f"), _fmt(eta, ".2f"), r["message"]]
        lines.append("| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines) + "\n"


def write_summary(result: BatchResult) -> None:
    """OUTDIR/summary.csv and OUTDIR/summary.md, each written whole then renamed into place."""
    result.outdir.mkdir(parents=True, exist_ok=True)
    for name, text in (("summary.csv", summary_csv(result.rows)), ("summary.md", summary_markdown(result))):
        write_file_atomic(result.outdir / name, "OUTDIR", lambda fh, text=text: fh.write(text), newline="")
