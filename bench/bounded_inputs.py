"""The six absurd one-key edits of issue 14 (and two scale variants), measured: exit code, wall time
and peak resident memory of `sloshplan run` in a fresh interpreter under a 1 GiB address-space limit.

    .venv/bin/python bench/bounded_inputs.py [-o docs/BOUNDED.md]

Wall times depend on the machine's load; the run's own budget is 60 s (budget.max_run_s).
"""

from __future__ import annotations

import argparse
import copy
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "data" / "scenes"
ADDRESS_SPACE_BYTES = 1024**3


def _edits() -> dict[str, tuple[str, object]]:
    def rest(s: dict) -> None:
        s["slosh"]["rest_s"] = 1.0e9

    def rate(s: dict) -> None:
        s.setdefault("export", {})["rate_hz"] = 1.0e9

    def far(s: dict) -> None:
        s["motion"]["control_points_m"][5][0] = 1.0e9

    def mm(s: dict) -> None:
        s["motion"]["control_points_m"][5][0] = 1000.0

    def up(s: dict) -> None:
        s["motion"]["control_points_m"][10][2] += 3.0

    def container(s: dict) -> None:
        s["tray"] = {"containers_xy_m": [[-0.075, 0.0], [0.075, 0.0], [1.0e7, 0.0]]}

    def scaled(factor: float):
        def edit(s: dict) -> None:
            s["motion"]["control_points_m"] = [[c * factor for c in p] for p in s["motion"]["control_points_m"]]
        return edit

    a, b = "trajectory_1a_4.yaml", "trajectory_2_4.yaml"
    return {"slosh.rest_s: 1e9": (a, rest), "export.rate_hz: 1e9": (a, rate),
            "control point at x = 1e9 m": (a, far), "control point at x = 1000 m": (a, mm),
            "trajectory_2_4 point 3 m up": (b, up), "container 10,000 km from O'": (a, container),
            "(scale) path x 30 (55 m long)": (a, scaled(30.0)), "(scale) path x 0.01 (18 mm long)": (a, scaled(0.01))}


def _limit() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (ADDRESS_SPACE_BYTES, ADDRESS_SPACE_BYTES))


def measure(scene: dict, work: Path) -> tuple[int, float, float, str]:
    """(exit code, wall s, peak RSS MB, stderr line) of one run."""
    path = work / "scene.yaml"
    path.write_text(yaml.safe_dump(scene))
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "sloshplan.pipeline.cli", "run", str(path), "-o",
                             str(work / "out")], cwd=work, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, preexec_fn=_limit, env=env)
    err = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)  # this child's own resource usage
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.monotonic() - t0
    rss = usage.ru_maxrss / 1024.0
    return proc.returncode, wall, rss, err.strip().splitlines()[-1] if err.strip() else ""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--out", type=Path, default=None, help="Markdown table to write")
    args = parser.parse_args()
    rows = ["| edit | exit | wall (s) | peak RSS (MB) | stderr |", "|---|---|---|---|---|"]
    for name, (file, edit) in _edits().items():
        scene = copy.deepcopy(yaml.safe_load((SCENES / file).read_text()))
        edit(scene)
        with tempfile.TemporaryDirectory() as tmp:
            code, wall, rss, line = measure(scene, Path(tmp))
        line = line.replace(tmp, "TMP").replace("|", "/")
        rows.append(f"| {name} | {code} | {wall:.1f} | {rss:.0f} | {line} |")
        print(rows[-1], flush=True)
    text = "\n".join(rows) + "\n"
    if args.out:
        args.out.write_text(__doc__.split("\n\n")[0] + "\n\n" + text)


if __name__ == "__main__":
    main()
