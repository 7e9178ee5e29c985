"""`sloshplan batch` at scale: 50 scene variants on 1 and on 2 local workers, warm compile cache.

The variants (free tray) cross four paths (thesis Path 1 with yaw pi and 2 pi, Path 2, a short
lift), five container counts (1, 2, 4, 6, 8), three sloshing limits and three liquids. The
steps, each in the same process and the same compile cache folder (emptied at the start):

1. first-shape compile cost: one scene planned with an empty cache, then again with the cache
   warm (each a fresh 1-worker batch); the difference is what compiling that OCP shape cost;
2. warm-up: the whole batch on 2 workers (compiles every other shape, workers racing for them);
3. timed: the batch with --force on 1 worker, then on 2 workers (every library already compiled);
   `--pairs 2` adds a (2, 1) pair, so a drift in the machine's load hits both sides.

Target (issue 13): wall on 2 workers <= 0.6 x wall on 1 worker. The machine's load average is
recorded next to the numbers (other jobs on a 2-core machine make the ratio noisy). Writes
bench/out/batch_scale.{json,md} and, with --doc, docs/BATCH.md.

    .venv/bin/python bench/batch_scale.py [--scenes 50] [--pairs N] [-o bench/out] [--doc docs/BATCH.md]
    .venv/bin/python bench/batch_scale.py --reuse bench/out/batch_scale.json --pairs 2   # timed runs only
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import shutil
import statistics
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import yaml  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCENES_DIR = ROOT / "data" / "scenes"
TARGET_RATIO = 0.6
PATHS = ("trajectory_1a_4", "trajectory_1b_4", "trajectory_2_4", "lift")
LIFT_POINTS_M = [[0.35, -0.35, 1.20], [0.40, -0.15, 1.32], [0.45, 0.10, 1.35], [0.50, 0.35, 1.25]]
COUNTS = (1, 2, 4, 6, 8)
LIMITS_M = (0.012, 0.015, 0.020)
LIQUIDS = ({"density_kg_m3": 1000.0, "viscosity_pa_s": 0.001},   # water
           {"density_kg_m3": 900.0, "viscosity_pa_s": 0.05},     # a light oil
           {"density_kg_m3": 1100.0, "viscosity_pa_s": 0.016})   # a glycol mix


def variant(k: int) -> dict[str, Any]:
    """Scene variant k (k < 60 gives distinct (path, count, limit) triples)."""
    path = PATHS[k % len(PATHS)]
    base = yaml.safe_load((SCENES_DIR / f"{'trajectory_1a_4' if path == 'lift' else path}.yaml").read_text())
    if path == "lift":
        base["motion"] = {"kind": "path", "control_points_m": LIFT_POINTS_M, "theta_rad": [0.0, 1.5707963268]}
    count, limit = COUNTS[k % len(COUNTS)], LIMITS_M[k % len(LIMITS_M)]
    liquid = LIQUIDS[(k // 2) % len(LIQUIDS)]
    base["name"] = f"v{k:02d}-{path.replace('_4', '')}-{count}c-{limit * 1e3:.0f}mm"
    base["tray"] = {"row": {"count": count, "pitch_m": 0.15}}
    base["container"]["liquid"] = dict(liquid)
    base["slosh"]["eta_limit_m"] = limit
    return base


def write_variants(folder: Path, n: int) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    files = []
    for k in range(n):
        f = folder / f"variant_{k:02d}.yaml"
        f.write_text(yaml.safe_dump(variant(k), sort_keys=False))
        files.append(f)
    return files


def timed_batch(files: list[Path], outdir: Path, workers: int, *, force: bool) -> dict[str, Any]:
    """One batch through the API `sloshplan batch` uses; wall, per-scene median, statuses."""
    from sloshplan.pipeline.scene_batch import PLANNED, run_scene_batch, status_counts

    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    res = run_scene_batch(files, outdir, workers=workers, force=force)
    wall = time.perf_counter() - t0
    walls = [r["wall_s"] for r in res.rows if r["status"] == PLANNED]
    cpus = [r["cpu_s"] for r in res.rows if r["status"] == PLANNED and r.get("cpu_s") is not None]
    return {"workers": workers, "wall_s": wall, "scenes": len(res.rows), "statuses": status_counts(res.rows),
            "median_scene_wall_s": statistics.median(walls) if walls else None,
            "sum_scene_wall_s": sum(walls), "sum_scene_cpu_s": sum(cpus) if cpus else None,
            "exit_code": res.exit_code, "load_before": load,
            "load_after": os.getloadavg()[0],
            "t_end_s": {r["scene"]: r["t_end_s"] for r in res.rows}}


def first_shape_cost(scene: Path, out: Path) -> dict[str, Any]:
    """Plan one scene with the (empty) cache cold, then warm; both in a fresh 1-worker batch."""
    cold = timed_batch([scene], out, 1, force=True)
    warm = timed_batch([scene], out, 1, force=True)
    c, w = cold["median_scene_wall_s"], warm["median_scene_wall_s"]
    return {"scene": scene.name, "cold_scene_wall_s": c, "warm_scene_wall_s": w,
            "compile_cost_s": (c - w) if c is not None and w is not None else None}


def run(n: int, out_dir: Path, *, pairs: int = 1, previous: dict[str, Any] | None = None) -> dict[str, Any]:
    """The whole bench; with `previous` (an earlier result) its warm cache, first-shape and warm-up
    numbers are reused and only the timed pairs run."""
    cache = out_dir / "batch_scale_cache"
    work = out_dir / "batch_scale"
    os.environ["SLOSHPLAN_CACHE_DIR"] = str(cache)  # the workers inherit it
    os.environ["SLOSHPLAN_OCP_JIT"] = "1"
    os.environ["SLOSHPLAN_COMPILE_WAIT_S"] = "inf"  # the warm-up compiles every shape; the timed batches load
    if previous is None:
        shutil.rmtree(cache, ignore_errors=True)
        shutil.rmtree(work, ignore_errors=True)
    files = write_variants(work / "scenes", n)
    print(f"batch_scale: {n} variants in {work / 'scenes'}, cache {cache}", flush=True)
    if previous is None:
        first = first_shape_cost(files[-1], work / "first")
        print(f"  first shape: cold {first['cold_scene_wall_s']:.2f} s, warm {first['warm_scene_wall_s']:.2f} s",
              flush=True)
        warmup = timed_batch(files, work / "out", 2, force=True)
        print(f"  warm-up (cold cache, 2 workers): {warmup['wall_s']:.1f} s", flush=True)
    else:
        first, warmup = previous["first_shape"], previous["warmup"]
    shapes = len(list(cache.glob("*.so")))
    runs: list[dict[str, Any]] = [] if previous is None else list(
        previous.get("runs") or [previous["one_worker"], previous["two_workers"]])
    for k in range(len(runs) // 2, len(runs) // 2 + pairs):  # alternate the order: (1, 2), (2, 1), ...
        for workers in ((1, 2) if k % 2 == 0 else (2, 1)):
            rec = timed_batch(files, work / "out", workers, force=True)
            runs.append(rec)
            print(f"  {workers} worker(s): {rec['wall_s']:.1f} s (load {rec['load_before']:.1f})", flush=True)
    one = [r for r in runs if r["workers"] == 1]
    two = [r for r in runs if r["workers"] == 2]
    same = all(r["t_end_s"] == one[0]["t_end_s"] for r in runs)
    return {"date_utc": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M"),
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                        "sched_autogroup": sched_autogroup()},
            "scenes": n, "first_shape": first, "warmup": warmup, "compiled_shapes": shapes,
            "runs": runs, "one_worker": one[0], "two_workers": two[0],
            "ratio": sum(r["wall_s"] for r in two) / sum(r["wall_s"] for r in one),
            "target_ratio": TARGET_RATIO, "same_t_end_on_1_and_2_workers": same}


def _f(v: Any, spec: str = ".2f") -> str:
    return "-" if v is None else format(v, spec)


def sched_autogroup() -> bool | None:
    """Whether the kernel shares CPU time per session (autogroup) rather than per process."""
    try:
        return Path("/proc/sys/kernel/sched_autogroup_enabled").read_text().strip() == "1"
    except OSError:
        return None


def _cores(rec: dict[str, Any]) -> str:
    """How many cores the batch's workers had on average: their CPU seconds over the batch wall."""
    cpu = rec.get("sum_scene_cpu_s")
    return "-" if cpu is None else f"{cpu / rec['wall_s']:.2f}"


def _pair_ratios(r: dict[str, Any]) -> str:
    """2-worker wall over 1-worker wall of each consecutive (1, 2) or (2, 1) pair of runs."""
    runs = r.get("runs", [r["one_worker"], r["two_workers"]])
    out = []
    for a, b in zip(runs[::2], runs[1::2]):
        one, two = (a, b) if a["workers"] == 1 else (b, a)
        out.append(f"{two['wall_s'] / one['wall_s']:.2f}")
    return ", ".join(out)


def markdown(r: dict[str, Any]) -> str:
    one, first, warm = r["one_worker"], r["first_shape"], r["warmup"]
    met = "met" if r["ratio"] <= r["target_ratio"] else "MISSED"
    rows = [(rec, str(rec["workers"])) for rec in r.get("runs", [r["one_worker"], r["two_workers"]])]
    lines = [
        "# `sloshplan batch` at scale", "",
        f"Generated by `bench/batch_scale.py` on {r['date_utc']} UTC ({r['machine']['cpus']} CPUs, "
        f"{r['machine']['platform']}, Python {r['machine']['python']}). {r['scenes']} free-tray scene variants "
        "(4 paths x 1-8 containers x 3 limits x 3 liquids), every output written as `sloshplan run` writes it "
        "(CSV, MCAP, plots).", "",
        "Timed batches in the order run (each after the warm-up, `--force`, every library in the cache):", "",
        "| workers | batch wall (s) | statuses | median per-scene wall (s) | sum of scene walls (s) | "
        "sum of scene CPU (s) | cores used (CPU / wall) | load avg before / after | ratio to the first 1-worker run |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for rec, w in rows:
        lines.append(f"| {w} | {rec['wall_s']:.1f} | {', '.join(f'{v} {k}' for k, v in rec['statuses'].items())} | "
                     f"{_f(rec['median_scene_wall_s'])} | {rec['sum_scene_wall_s']:.1f} | "
                     f"{_f(rec.get('sum_scene_cpu_s'), '.1f')} | {_cores(rec)} | "
                     f"{rec['load_before']:.2f} / {rec['load_after']:.2f} | {rec['wall_s'] / one['wall_s']:.2f} |")
    lines += [
        "",
        f"Target: 2 workers <= {r['target_ratio']} x 1 worker (warm cache), as the sum of the 2-worker walls "
        f"over the sum of the 1-worker walls: **{r['ratio']:.2f}, {met}**. "
        f"Same t_end per scene on 1 and 2 workers: {r['same_t_end_on_1_and_2_workers']}. Per pair (in the "
        f"order run): {_pair_ratios(r)}.", "",
        f"First-shape compile cost ({first['scene']}, a fresh 1-worker batch each): "
        f"{_f(first['cold_scene_wall_s'])} s with an empty cache, {_f(first['warm_scene_wall_s'])} s warm: "
        f"**{_f(first['compile_cost_s'])} s** to compile its OCP. The warm-up batch (empty cache but that "
        f"scene's, 2 workers) took {warm['wall_s']:.1f} s and left {r['compiled_shapes']} compiled libraries "
        f"in the cache for {r['scenes']} scenes: the OCP is compiled per problem shape (transcription, "
        "solver, N, constrained containers, model, rows on), the path, tray, liquid and limits being "
        "parameters, so variants of one shape load the same library and a fresh worker compiles each "
        "shape it meets at most once (the file lock lets one worker compile while the others wait).", "",
        "The timed batches run one after the other on a machine shared with other jobs; the load "
        "average (1 min) says how busy it was. A load above about 2 on 2 cores means the second worker "
        "had no free core and the ratio tells more about the neighbours than about the batch. The CPU "
        "columns separate the two: the sum of the workers' CPU seconds is the work (it should not grow "
        "with the worker count), and CPU / wall is how many cores the workers actually got.",
    ]
    if r["machine"].get("sched_autogroup"):
        lines += ["", "This kernel has `sched_autogroup` on: CPU time is shared between *sessions*, not "
                  "processes, so on a busy machine the batch's workers (all in the session that started "
                  "it) share one session's slice however many there are. Where CPU / wall stays the same "
                  "for 1 and 2 workers, the second worker got no extra CPU and the wall ratio cannot drop; "
                  "on an idle 2-core machine the 2-worker wall would be about half the 2-worker CPU sum "
                  "(an estimate, not measured here)."]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=50)
    ap.add_argument("-o", "--out-dir", type=Path, default=ROOT / "bench" / "out")
    ap.add_argument("--doc", type=Path, default=None, help="also write the table here (docs/BATCH.md)")
    ap.add_argument("--pairs", type=int, default=1, help="timed (1, 2)-worker pairs, alternating order")
    ap.add_argument("--reuse", type=Path, default=None,
                    help="an earlier batch_scale.json: keep its warm cache and runs, add timed pairs")
    ap.add_argument("--render", type=Path, default=None, help="only re-render a batch_scale.json")
    a = ap.parse_args()
    a.out_dir.mkdir(parents=True, exist_ok=True)
    if a.render:
        result = json.loads(a.render.read_text())
    else:
        previous = json.loads(a.reuse.read_text()) if a.reuse else None
        result = run(a.scenes, a.out_dir, pairs=a.pairs, previous=previous)
    md = markdown(result)
    (a.out_dir / "batch_scale.json").write_text(json.dumps(result, indent=1, default=str))
    (a.out_dir / "batch_scale.md").write_text(md)
    if a.doc is not None:
        a.doc.write_text(md)
    print(md)


if __name__ == "__main__":
    main()
