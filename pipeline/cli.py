"""The `sloshplan` command line: run, batch, check, prepare, cache, schema, simulate, bench.

Exit codes (CONTRACT.md): 0 planned and verified; 2 bad input (one line on stderr naming the key
or file, nothing written); 3 no plan meets the limits (OUTDIR/report.json says why, no
controller file); 1 internal error (one line; `--debug` shows the traceback).
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Optional

# The OCP's and the verifier's linear algebra is small; threaded BLAS only contends with the
# multi-start / sweep worker processes on a 2-core machine. Set before numpy loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import typer  # noqa: E402

from sloshplan import budget  # noqa: E402  (its clock starts with the process)
from sloshplan import jit  # noqa: E402
from sloshplan.errors import SceneError, SloshplanError  # noqa: E402
from sloshplan.outputs import check_output_folder  # noqa: E402
from sloshplan.switches import check_switches  # noqa: E402

logger = logging.getLogger(__name__)

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Time-optimal anti-sloshing motion planning for trays of liquid-filled containers.")

_STATE: dict[str, Any] = {"debug": False, "started_at": None}


def _err(line: str) -> None:
    sys.stderr.write(" ".join(line.split()) + "\n")
    sys.stderr.flush()


def _error_line(exc: SloshplanError) -> str:
    msg = exc.one_line()
    if isinstance(exc, SceneError):
        prefix = [p for p in (exc.file, exc.key) if p and str(p) not in msg]
        msg = ": ".join([*map(str, prefix), msg])
    return msg


def _guarded(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Map errors to exit codes with one line on stderr; tracebacks only with --debug."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            check_switches()  # a typo in an on/off variable is bad input before anything starts
            return fn(*args, **kwargs)
        except typer.Exit:
            raise
        except SloshplanError as exc:
            if _STATE["debug"]:
                logger.exception("failed")
            code = exc.exit_code
            kind = {2: "bad input", 3: "no plan"}.get(code, "error")
            _err(f"sloshplan: {kind}: {_error_line(exc)}" +
                 ("" if code in (2, 3) else " (rerun with --debug for the traceback)"))
            raise typer.Exit(code)
        except KeyboardInterrupt:
            _err("sloshplan: interrupted")
            raise typer.Exit(130)
        except Exception as exc:  # a bug: keep the user's terminal clean unless asked
            if _STATE["debug"]:
                raise
            _err(f"sloshplan: internal error: {type(exc).__name__}: {exc} "
                 "(rerun with --debug for the traceback)")
            raise typer.Exit(1)

    return wrapper


@app.callback()
def _root(debug: bool = typer.Option(False, "--debug", help="Show tracebacks and debug logging.")) -> None:
    _STATE["debug"] = debug
    if debug:
        logging.basicConfig(level=logging.DEBUG, format="%(levelname)s %(name)s: %(message)s")


@contextlib.contextmanager
def _native_stderr_captured() -> Any:
    """Route file descriptor 2 into a temporary file while the planner runs (not with --debug).

    Numerical libraries (CasADi, IPOPT) print warnings from C++ straight to fd 2; the contract
    allows one line on stderr, so their text goes to the debug log instead.
    """
    if _STATE["debug"]:
        yield
        return
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):
        yield
        return
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield
        finally:
            with contextlib.suppress(Exception):
                sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            text = sink.read().decode(errors="replace").strip()
            if text:
                logger.debug("solver output on stderr:\n%s", text)


def _console() -> Any:
    from rich.console import Console

    return Console()


class _StageProgress:
    """A rich spinner per stage on a terminal; silent otherwise."""

    def __init__(self, console: Any) -> None:
        from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

        self.console = console
        self.progress = Progress(SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(),
                                 console=console, transient=True)
        self.task: Any = None

    def __enter__(self) -> "_StageProgress":
        self.progress.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.progress.stop()

    def __call__(self, name: str, event: str, record: Any) -> None:
        if event == "start":
            self.task = self.progress.add_task(f"{name} ...", total=None)
            return
        if self.task is not None:
            self.progress.remove_task(self.task)
            self.task = None
        mark = "[green]ok[/]" if record.status == "ok" else f"[red]{record.status}[/]"
        self.console.print(f"  {name:<10} {mark}  {record.wall_s:7.3f} s", highlight=False)


def _summary(console: Any, result: Any) -> None:
    """The end-of-run table: rich on a terminal, plain unwrapped lines otherwise."""
    from sloshplan.pipeline.report import summary_rows

    if not console.is_terminal:
        for label, value in summary_rows(result):
            typer.echo(f"{label:<30} {value}")
        return
    from rich.table import Table

    table = Table(show_header=False, box=None, pad_edge=False)
    table.add_column(style="bold")
    table.add_column()
    for label, value in summary_rows(result):
        table.add_row(label, value)
    console.print(table)


@app.command()
@_guarded
def run(scene: Path = typer.Argument(..., help="Scene file (YAML)."),
        outdir: Optional[Path] = typer.Option(None, "-o", "--outdir",
                                              help="Output folder (default out/<scene name>/).")) -> None:
    """Plan, verify and export SCENE into OUTDIR."""
    from sloshplan.pipeline.run import plan_and_export

    jit.compile_wait_s()  # a bad SLOSHPLAN_COMPILE_WAIT_S is bad input before anything runs
    console = _console()
    with _native_stderr_captured():
        if console.is_terminal:
            with _StageProgress(console) as progress:
                result = plan_and_export(scene, outdir, progress=progress, started_at=_STATE["started_at"])
        else:
            result = plan_and_export(scene, outdir, started_at=_STATE["started_at"])
    _summary(console, result)
    if result.error is not None:
        stage = f" in stage {result.failed_stage}" if result.failed_stage else ""
        _err(f"sloshplan: no plan{stage}: {_error_line(result.error)}; see {result.outdir / 'report.json'}")
        raise typer.Exit(result.error.exit_code)


@app.command()
@_guarded
def batch(scenes: list[Path] = typer.Argument(..., help="Scene files and/or folders of *.yaml scenes."),
          outdir: Path = typer.Option(..., "-o", "--outdir", help="Output folder: OUTDIR/<scene name>/, summary.csv."),
          workers: int = typer.Option(2, "--workers", help="Worker processes (local pool or LocalCluster)."),
          scheduler: Optional[str] = typer.Option(None, "--scheduler",
                                                  help="Dask scheduler tcp://HOST:PORT, or 'local' for a LocalCluster."),
          force: bool = typer.Option(False, "--force", help="Plan again scenes already planned from the same content.")) -> None:
    """Plan many scenes into OUTDIR/<scene name>/ and write OUTDIR/summary.csv and summary.md."""
    from sloshplan.pipeline.batch_progress import PlainProgress, RichProgress
    from sloshplan.pipeline.scene_batch import run_scene_batch, status_counts

    jit.compile_wait_s()  # as in run: checked before any worker starts
    console = _console()
    progress = RichProgress(console) if console.is_terminal else PlainProgress(typer.echo)
    with _native_stderr_captured():
        result = run_scene_batch(scenes, outdir, workers=workers, scheduler=scheduler, force=force,
                                 progress=progress)
    counts = ", ".join(f"{n} {s}" for s, n in status_counts(result.rows).items())
    typer.echo(f"batch: {len(result.rows)} scene(s): {counts}; wall {result.wall_s:.1f} s; "
               f"summary in {outdir / 'summary.md'}")
    if result.exit_code != 0:
        failed = sum(r["status"] not in ("planned", "skipped") for r in result.rows)
        _err(f"sloshplan: batch: {failed} of {len(result.rows)} scene(s) not planned; "
             f"see {outdir / 'summary.csv'}")
        raise typer.Exit(result.exit_code)


@app.command()
@_guarded
def check(scene: Path = typer.Argument(..., help="Scene file (YAML).")) -> None:
    """Validate SCENE (keys, types, ranges, path geometry) without planning."""
    from sloshplan.pipeline.run import run as run_stages
    from sloshplan.pipeline.scene import load_scene

    sc = load_scene(scene)
    with _native_stderr_captured():
        result = run_stages(sc, until="path")
    if result.error is not None:
        raise result.error
    robot = "free tray"
    if sc.robot is not None:  # the URDF, its chain (tip_frame, base_frame, locked joints) and limits
        from sloshplan.robot import load_robot

        kwargs = sc.robot.load_kwargs(base_dir=scene.resolve().parent)
        arm = load_robot(kwargs.pop("model"), **kwargs)
        robot = f"{sc.robot.model} ({arm.n_joints} joints to {arm.tip_frame})"
    n = sc.tray_layout().count
    typer.echo(f"ok: {scene}: scene '{sc.name}', {n} container(s), {robot}, "
               f"path {result.path.length_m:.3f} m")


@app.command()
@_guarded
def prepare(scenes: list[Path] = typer.Argument(..., help="Scene files (YAML).")) -> None:
    """Plan SCENES once (nothing written), then build their compiled problems for this CPU.

    Builds use -O3 -march=native (about twice a first compile); later runs on this kind of CPU load them."""
    from sloshplan.pipeline.prepare import prepare as prepare_native

    with _native_stderr_captured():
        done = prepare_native(scenes, echo=typer.echo)
    for name, t_end in done.scenes:
        typer.echo(f"planned: {name}: t_end {t_end:.4f} s")
    for b in done.builds:
        how = f"compiled in {b.wall_s:.1f} s" if b.compiled else "already built"
        typer.echo(f"native build: {b.tag}: {b.path} ({how})")
    for tag, name in done.not_built:
        typer.echo(f"native build: {tag}: not built ({name} was asked for but never compiled: no C compiler, "
                   "a compile that failed or is still running, or one a run refused while another ran)")
    if not done.builds:
        typer.echo("native build: none (the plans loaded no compiled problem: optimizer.jit off, "
                   "SLOSHPLAN_OCP_JIT=0 or no C compiler)")


def _mb(n_bytes: int) -> str:
    return f"{n_bytes / budget.BYTES_PER_MB:.1f} MB"


@app.command()
@_guarded
def cache(prune_days: Optional[float] = typer.Option(None, "--prune-days", min=0.0,
                                                     help="Remove libraries not loaded for this many days."),
          dry_run: bool = typer.Option(False, "--dry-run", help="--prune-days: list what would go, remove nothing.")
          ) -> None:
    """Show the compile cache (SLOSHPLAN_CACHE_DIR), or remove what has not been loaded for a while.

    A library's last use is its modification time, set on every load. A native build goes with its -O1 library."""
    from sloshplan.cache import inventory, prune

    if dry_run and prune_days is None:
        raise SceneError("--dry-run lists what --prune-days would remove: give --prune-days too", key="--dry-run")
    inv = inventory()
    now = time.time()
    natives = [e for e in inv.entries if e.native_cpu is not None]
    here = [e for e in natives if e.native_cpu == jit.cpu_id()]
    typer.echo(f"cache: {inv.directory} ({_mb(inv.total_bytes)})")
    typer.echo(f"libraries: {len(inv.entries) - len(natives)} -O1, {len(here)} native for this CPU, "
               f"{len(natives) - len(here)} native for other CPUs")
    unfinished = sum(not e.finished for e in inv.entries)
    if unfinished:
        typer.echo(f"of these not built (yet): {unfinished} (a compile still running, cut short or failed)")
    if inv.entries:
        idle = sorted(e.idle_days(now) for e in inv.entries)
        typer.echo(f"last loaded: {idle[0]:.1f} to {idle[-1]:.1f} days ago")
    if prune_days is None:
        return
    done = prune(inv, prune_days, dry_run=dry_run, now_s=now)
    verb = "would remove" if dry_run else "removed"
    typer.echo(f"{verb}: {len(done.removed)} libraries and {len(done.leftovers)} leftovers of unfinished writes "
               f"not used for {prune_days:g} days ({_mb(done.freed_bytes)})")
    for entry in done.busy:
        typer.echo(f"left: {entry.folder / entry.name} (another process holds its lock)")


@app.command()
@_guarded
def schema() -> None:
    """Print the scene file's JSON Schema."""
    from sloshplan.pipeline.scene import scene_json_schema

    typer.echo(json.dumps(scene_json_schema(), indent=2))


@app.command()
@_guarded
def simulate(motion: Path = typer.Argument(..., help="Tray motion CSV: t_s,x_m,y_m,z_m,theta_rad."),
             radius_m: float = typer.Option(..., "--radius-m", help="Container radius (m)."),
             fill_height_m: float = typer.Option(..., "--fill-height-m", help="Liquid fill height (m)."),
             offsets_m: Optional[str] = typer.Option(None, "--offsets-m",
                                                     help="Container offsets on the tray 'X1,Y1;X2,Y2' (m)."),
             model: str = typer.Option("NL", "--model", help="NL | L | Lp | NLp | Lvd | NLvd | envelope (max of NL, Lp)."),
             out: Path = typer.Option(..., "-o", "--out", help="Output CSV: t_s,eta_0_m,...")) -> None:
    """Run a sloshing model on a given tray motion."""
    from sloshplan.pipeline.simulate import parse_offsets, simulate_file

    offsets = parse_offsets(offsets_m) if offsets_m is not None else None
    kwargs: dict[str, Any] = {"radius_m": radius_m, "fill_height_m": fill_height_m, "model": model,
                              "out_csv": out}
    if offsets is not None:
        kwargs["offsets_m"] = offsets
    simulate_file(motion, **kwargs)
    typer.echo(f"wrote {out}")


@app.command()
@_guarded
def bench(full: bool = typer.Option(False, "--full", help="The whole reference set (slow)."),
          out_dir: Path = typer.Option(Path("bench/out"), "-o", "--out-dir", help="Results folder."),
          sweep: bool = typer.Option(False, "--sweep", help="Only the thesis' initial-guess sweep (sec. 3.3.1)."),
          sets: int = typer.Option(77, "--sets", help="--sweep: parameter sets (the first N of 77)."),
          workers: int = typer.Option(2, "--workers", help="--sweep: worker processes."),
          scheduler: Optional[str] = typer.Option(None, "--scheduler",
                                                  help="--sweep: Dask scheduler tcp://HOST:PORT, or 'local'.")) -> None:
    """Run the reference benchmarks side by side with the thesis-style formulation."""
    check_output_folder(out_dir, "--out-dir")
    if sweep:
        from sloshplan.pipeline.batch import N_PARAMETER_SETS, run_sweep
        from sloshplan.pipeline.runner import check_workers

        check_workers(workers)
        if not 1 <= sets <= N_PARAMETER_SETS:
            raise SceneError(f"--sets must be 1..{N_PARAMETER_SETS} (got {sets})", key="--sets")
        with _native_stderr_captured():
            summary = run_sweep(n_sets=sets, workers=workers, scheduler=scheduler, out_dir=out_dir,
                                progress=_console().is_terminal)
        typer.echo(summary["markdown"])
        typer.echo(f"results in {out_dir / 'sweep.md'}")
        return
    from sloshplan.pipeline.bench import run_bench

    run_bench(full=full, out_dir=out_dir)
    typer.echo(f"results in {out_dir}")


def main() -> None:
    """Console-script entry point: command-line usage errors are one line too (exit 2)."""
    _STATE["started_at"] = budget.process_start()  # a run's time budget includes the start-up
    try:
        code = app(standalone_mode=False, prog_name="sloshplan")
    except typer.TyperException as exc:  # from the argument parser: missing or malformed options
        message = exc.format_message() if hasattr(exc, "format_message") else str(exc)
        if message.strip():  # (bare `sloshplan` has printed the help instead)
            _err(f"sloshplan: bad input: {message} (see sloshplan --help)")
        code = int(getattr(exc, "exit_code", 2) or 2)
    except KeyboardInterrupt:
        _err("sloshplan: interrupted")
        code = 130
    sys.exit(code or 0)


if __name__ == "__main__":
    main()
