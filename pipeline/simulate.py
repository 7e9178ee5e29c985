"""`sloshplan simulate`: run a sloshing model on a tray motion read from a CSV (CONTRACT.md).

MOTION.csv (`t_s,x_m,y_m,z_m,theta_rad`) in, ETA.csv (`t_s,eta_0_m,eta_1_m,...`) out, one column
per container, covering the motion and `rest_s` (>= 3 s) of rest after it. Everything is
validated before anything is written, and the output is written atomically.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np

from sloshplan.errors import InputFileError, ModelDivergedError, SceneError
from sloshplan.outputs import check_output_file, write_file_atomic
from sloshplan.pipeline.scene import TRAY_BOUND_M, validate_container
from sloshplan.stages import slosh
from sloshplan.stages.artifacts import TrayLayout
from sloshplan.stages.motion import read_motion_csv
from sloshplan.stages.verify import ENVELOPE, VERIFY_MODELS, envelope_heights, simulate

logger = logging.getLogger(__name__)

CONTAINER_OPTIONS = {"radius_m": "--radius-m", "fill_height_m": "--fill-height-m",
                     "liquid.density_kg_m3": "density_kg_m3", "liquid.viscosity_pa_s": "viscosity_pa_s"}
"""The scene's container keys as simulate_file names them (its CLI options where it has them)."""
MIN_REST_S = 3.0
"""The output covers at least this long after the motion (CONTRACT.md)."""
OUT_KEY = "-o"
"""The option that names the output file (in its messages)."""


def parse_offsets(text: str) -> list[tuple[float, float]]:
    """Container positions on the tray from "x1,y1;x2,y2;..." (m). Raises SceneError on junk."""
    key = "--offsets-m"
    items = [item for item in str(text).strip().split(";")]
    if items and items[-1].strip() == "" and len(items) > 1:
        items = items[:-1]  # tolerate one trailing ';'
    offsets: list[tuple[float, float]] = []
    for k, item in enumerate(items, start=1):
        parts = item.split(",")
        if len(parts) != 2:
            raise SceneError(f"{key}: container {k}: expected 'x,y' in metres, got {item.strip()!r}", key=key)
        try:
            x, y = float(parts[0]), float(parts[1])
        except ValueError:
            raise SceneError(f"{key}: container {k}: not a number in {item.strip()!r}", key=key) from None
        if not (math.isfinite(x) and math.isfinite(y)):
            raise SceneError(f"{key}: container {k}: offsets must be finite, got {item.strip()!r}", key=key)
        if math.hypot(x, y) > TRAY_BOUND_M:
            raise SceneError(f"{key}: container {k}: {math.hypot(x, y):.6g} m from O', farther than any tray is "
                             f"long ({TRAY_BOUND_M:g} m, as in a scene): a length in mm typed as m?", key=key)
        offsets.append((x, y))
    return offsets


def _positive(value: float, key: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise SceneError(f"{key}: expected a number, got {value!r}", key=key) from None
    if not (math.isfinite(v) and v > 0):
        raise SceneError(f"{key}: must be positive, got {value!r}", key=key)
    return v


def _model_name(model: str) -> str:
    if str(model).lower() == ENVELOPE:
        return ENVELOPE
    try:
        return slosh.get_model(str(model)).name
    except ValueError:
        raise SceneError(f"--model: unknown sloshing model {model!r}; choose one of "
                         f"{', '.join(VERIFY_MODELS)}", key="--model") from None


def _write_table(path: Path, header: str, table: np.ndarray) -> None:
    """Write the CSV whole (`outputs.write_file_atomic`: beside `path`, then renamed into place)."""
    def write(fh) -> None:
        fh.write(header + "\n")
        np.savetxt(fh, table, fmt=",".join(["%.6f"] + ["%.9e"] * (table.shape[1] - 1)), delimiter=",")

    write_file_atomic(path, OUT_KEY, write, newline="\n")


def simulate_file(motion_csv: Path, *, radius_m: float, fill_height_m: float,
                  offsets_m: list[tuple[float, float]] | None = None, model: str = "NL", out_csv: Path,
                  density_kg_m3: float = 1000.0, viscosity_pa_s: float = 1e-3, rest_s: float = MIN_REST_S,
                  sample_hz: float = 2000.0, output_hz: float = 1000.0) -> Path:
    """Simulate `model` (L, NL, Lp, NLp, Lvd, NLvd or envelope) on the motion in `motion_csv`.

    Writes `out_csv` with `t_s,eta_0_m,...` at `output_hz` (Hz; integration at `sample_hz`), from
    t = 0 to at least t_end + max(rest_s, 3 s). Raises SceneError / InputFileError (exit code 2)
    on bad arguments or a bad file, before anything is written. Returns `out_csv`.
    """
    check_output_file(Path(out_csv), OUT_KEY)
    radius = _positive(radius_m, "--radius-m")
    fill = _positive(fill_height_m, "--fill-height-m")
    density = _positive(density_kg_m3, "density_kg_m3")
    viscosity = _positive(viscosity_pa_s, "viscosity_pa_s")
    validate_container({"radius_m": radius, "fill_height_m": fill,
                        "liquid": {"density_kg_m3": density, "viscosity_pa_s": viscosity}}, keys=CONTAINER_OPTIONS)
    name = _model_name(model)
    rest = max(float(rest_s), MIN_REST_S)
    _positive(sample_hz, "sample_hz")
    _positive(output_hz, "output_hz")
    decimate = sample_hz / output_hz
    if abs(decimate - round(decimate)) > 1e-9 or round(decimate) < 1:
        raise SceneError(f"output_hz: {output_hz:g} Hz must divide sample_hz {sample_hz:g} Hz", key="output_hz")
    try:
        tray = TrayLayout(np.asarray(offsets_m if offsets_m is not None else [(0.0, 0.0)], dtype=float))
    except ValueError as exc:
        raise SceneError(f"--offsets-m: {exc}", key="--offsets-m") from None
    motion = read_motion_csv(Path(motion_csv))
    constants = slosh.container_constants(radius, fill, density_kg_m3=density, viscosity_pa_s=viscosity)
    try:
        if name == ENVELOPE:
            t_s, eta, _ = envelope_heights(motion, tray, constants, rest_s=rest, sample_hz=sample_hz,
                                           error_estimate=False)
        else:
            sim = simulate(motion, tray, constants, model=name, rest_s=rest, sample_hz=sample_hz,
                           error_estimate=False)
            t_s, eta = sim.t_s, sim.eta_m
    except ModelDivergedError as exc:  # the motion file is what it ran away on
        raise InputFileError(f"{motion_csv}: {exc.one_line()}", file=str(motion_csv)) from None
    step = int(round(decimate))
    table = np.column_stack([t_s, eta])[::step]
    header = ",".join(["t_s"] + [f"eta_{i}_m" for i in range(tray.count)])
    out = Path(out_csv)
    _write_table(out, header, table)
    logger.info("%s: %s on %d containers, %d rows, peak %.2f mm", out, name, tray.count, table.shape[0],
                1e3 * float(np.max(eta)))
    return out
