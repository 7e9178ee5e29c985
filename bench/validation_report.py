"""The thesis' sloshing models against measured sloshing (data/validation, nine robot runs).

For each run: simulate NL and L_p (and their envelope) on the commanded motion (R = 49 mm,
h = 80 mm, container on the yaw axis, water), align time as data/validation/README.txt says
(``motion_start_in_measured_s``, then a cross-correlation refinement within +-2 s), and compare
over the motion plus 2 s: predicted peak, measured peak (abs), RMS error. No constant is tuned.

Rerun by hand: ``python -m bench.validation_report`` (from the repository root) rewrites
docs/VALIDATION.md.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path
from typing import Any

import numpy as np

from sloshplan.stages import slosh
from sloshplan.stages.artifacts import TrayLayout
from sloshplan.stages.motion import read_motion_csv
from sloshplan.stages.verify import ENVELOPE, simulate

logger = logging.getLogger(__name__)

COMPARE_AFTER_S = 2.0
"""Compare over the motion plus this long."""
ALIGN_SEARCH_S = 2.0
ALIGN_COARSE_STEP_S = 1e-2
ALIGN_STEP_S = 1e-3
"""Shift search: 10 ms steps over +-2 s, then 1 ms steps within +-10 ms of the best."""
SAMPLE_HZ = 2000.0
MODES = ("NL", "Lp", ENVELOPE)
MOTION_KINDS = {
    "LE": "a figure-eight with the container spinning on its own axis",
    "RD": "a circle of 0.3 m run twice with the container counter-spinning",
    "TRD": "a partial circle on a 1 m translation",
}

DOC_PATH = Path(__file__).resolve().parents[1] / "docs" / "VALIDATION.md"


def data_dir() -> Path:
    return Path(str(files("sloshplan.data").joinpath("validation")))


@dataclass(frozen=True)
class ModeResult:
    mode: str
    peak_m: float  # predicted peak over [0, t_end + 2 s]
    t_peak_s: float
    rms_error_m: float  # against |measured| at the measured samples, own alignment
    shift_s: float  # cross-correlation refinement added to motion_start_in_measured_s
    correlation: float


@dataclass(frozen=True)
class RunResult:
    name: str
    motion: str
    t_end_s: float
    measured_peak_m: float  # max |eta| over the window at the NL alignment
    t_measured_peak_s: float  # in model time (s from the motion start)
    modes: dict[str, ModeResult]
    vortex_max_m: float  # largest forced-vortex term R^2 thd^2 / (4 g) of the run

    def ratio(self, mode: str) -> float:
        """Predicted / measured peak."""
        return self.modes[mode].peak_m / self.measured_peak_m


def _window(t_model: np.ndarray, t_end_s: float) -> np.ndarray:
    return (t_model >= 0.0) & (t_model <= t_end_s + COMPARE_AFTER_S)


def _correlation(t_meas: np.ndarray, eta_meas_abs: np.ndarray, start_s: float, shift_s: float,
                 t_grid: np.ndarray, eta_model: np.ndarray, t_end_s: float) -> float:
    tm = t_meas - start_s - shift_s
    w = _window(tm, t_end_s)
    if np.count_nonzero(w) < 10:
        return -math.inf
    return float(np.corrcoef(np.interp(tm[w], t_grid, eta_model), eta_meas_abs[w])[0, 1])


def _align(t_meas: np.ndarray, eta_meas_abs: np.ndarray, start_s: float, t_grid: np.ndarray,
           eta_model: np.ndarray, t_end_s: float) -> tuple[float, float]:
    """Shift in [-2, 2] s maximizing the correlation of |measured| and model over the window."""
    def best_of(shifts: np.ndarray) -> tuple[float, float]:
        corr = [_correlation(t_meas, eta_meas_abs, start_s, s, t_grid, eta_model, t_end_s) for s in shifts]
        k = int(np.argmax(corr))
        return float(shifts[k]), float(corr[k])

    coarse, _ = best_of(np.arange(-ALIGN_SEARCH_S, ALIGN_SEARCH_S + 1e-9, ALIGN_COARSE_STEP_S))
    fine = coarse + np.arange(-ALIGN_COARSE_STEP_S, ALIGN_COARSE_STEP_S + 1e-9, ALIGN_STEP_S)
    return best_of(fine[np.abs(fine) <= ALIGN_SEARCH_S + 1e-9])


def compare_run(run: dict[str, Any], directory: Path | None = None) -> RunResult:
    """Simulate one run of the manifest and compare it with the measured heights."""
    directory = directory or data_dir()
    motion = read_motion_csv(directory / run["files"]["commanded"])
    measured = np.loadtxt(directory / run["files"]["measured"], delimiter=",", skiprows=1)
    t_meas, eta_abs = measured[:, 0], np.abs(measured[:, 1]) * 1e-3
    constants = slosh.container_constants(run["R_m"], run["fill_height_m"])
    tray = TrayLayout(np.array([run["container_offset_m"]], dtype=float))
    t_end = motion.t_end_s
    heights: dict[str, np.ndarray] = {}
    t_grid = None
    for name in ("NL", "Lp"):
        sim = simulate(motion, tray, constants, model=name, rest_s=COMPARE_AFTER_S, sample_hz=SAMPLE_HZ,
                       error_estimate=False)
        heights[name], t_grid = sim.eta_m[:, 0], sim.t_s
    heights[ENVELOPE] = np.maximum(heights["NL"], heights["Lp"])
    start = float(run["motion_start_in_measured_s"])
    in_window = t_grid <= t_end + COMPARE_AFTER_S
    modes = {}
    for mode in MODES:
        shift, corr = _align(t_meas, eta_abs, start, t_grid, heights[mode], t_end)
        tm = t_meas - start - shift
        w = _window(tm, t_end)
        rms = float(np.sqrt(np.mean((np.interp(tm[w], t_grid, heights[mode]) - eta_abs[w]) ** 2)))
        i = int(np.argmax(np.where(in_window, heights[mode], -np.inf)))
        modes[mode] = ModeResult(mode, float(heights[mode][i]), float(t_grid[i]), rms, shift, corr)
    tm = t_meas - start - modes["NL"].shift_s
    w = np.flatnonzero(_window(tm, t_end))
    j = int(w[np.argmax(eta_abs[w])])
    thd = motion.state(t_grid).thd_rad_s
    vortex = float(np.max(slosh.vortex_height(constants, thd)))
    return RunResult(run["name"], run["motion"], t_end, float(eta_abs[j]), float(tm[j]), modes, vortex)


def validation_table(directory: Path | None = None) -> list[RunResult]:
    """Every run of data/validation/manifest.json, compared."""
    directory = directory or data_dir()
    manifest = json.loads((directory / "manifest.json").read_text())
    return [compare_run(run, directory) for run in manifest["runs"]]


def summary(results: list[RunResult]) -> dict[str, dict[str, float]]:
    """Per mode: worst shortfall below the measured peak (fraction), runs below, mean ratio."""
    out = {}
    for mode in MODES:
        ratios = np.array([r.ratio(mode) for r in results])
        out[mode] = {"worst_shortfall": float(max(0.0, 1.0 - ratios.min())),
                     "runs_below_measured": int(np.sum(ratios < 1.0)),
                     "mean_ratio": float(ratios.mean()), "max_ratio": float(ratios.max()),
                     "mean_rms_mm": float(np.mean([r.modes[mode].rms_error_m for r in results]) * 1e3)}
    return out


def render(results: list[RunResult]) -> str:
    """docs/VALIDATION.md."""
    mm = 1e3
    lines = [
        "# The sloshing models against measured sloshing",
        "",
        "Generated by `python -m bench.validation_report` (bench/validation_report.py); do not edit by hand.",
        "",
        "Data: data/validation (nine single-container robot runs, water, R = 49 mm, h = 80 mm, container",
        "on the yaw axis; commanded motion and video-measured highest-point height; MIT-licensed source,",
        "see data/validation/README.txt). Models: the thesis' NL and L_p with the constants of eqs. 2.2-2.7,",
        "nothing tuned to the data; `envelope` is the conservative verification mode (per-sample maximum",
        "of NL and L_p, `verify(..., model=\"envelope\")`). Integration: RK4 at 2 kHz from rest (agrees with",
        "DOP853 at rtol 1e-10 to about 1e-12 m).",
        "",
        "Alignment: model time = measured t_s - motion_start_in_measured_s - shift, the shift refined per",
        f"model by maximizing the correlation of |measured| and the model height within +-{ALIGN_SEARCH_S:g} s",
        f"(steps {ALIGN_COARSE_STEP_S * 1e3:g} ms, then {ALIGN_STEP_S * 1e3:g} ms). Window: the motion plus {COMPARE_AFTER_S:g} s. Peaks: model maximum",
        "over the window (2 kHz), measured maximum of |eta| over the window (60 fps, NL alignment).",
        "RMS: model minus |measured| at the measured samples, each model at its own alignment.",
        "",
        "| run | T (s) | measured peak (mm) | NL peak (mm) | NL / meas | Lp peak (mm) | Lp / meas | envelope / meas | RMS NL (mm) | RMS Lp (mm) | RMS env (mm) | shift NL / Lp (s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        nl, lp, env = (r.modes[m] for m in MODES)
        lines.append(
            f"| {r.name} | {r.t_end_s:.2f} | {r.measured_peak_m * mm:.1f} | {nl.peak_m * mm:.1f} | "
            f"{r.ratio('NL'):.2f} | {lp.peak_m * mm:.1f} | {r.ratio('Lp'):.2f} | {r.ratio(ENVELOPE):.2f} | "
            f"{nl.rms_error_m * mm:.2f} | {lp.rms_error_m * mm:.2f} | {env.rms_error_m * mm:.2f} | "
            f"{nl.shift_s:+.3f} / {lp.shift_s:+.3f} |")
    lines += ["", "## How far each mode falls below the measured peaks", "",
              "| mode | runs below measured | worst shortfall | mean predicted / measured | max predicted / measured | mean RMS (mm) |",
              "|---|---|---|---|---|---|"]
    for mode, s in summary(results).items():
        lines.append(f"| {mode} | {s['runs_below_measured']} of {len(results)} | {100 * s['worst_shortfall']:.0f} % | "
                     f"{s['mean_ratio']:.2f} | {s['max_ratio']:.2f} | {s['mean_rms_mm']:.2f} |")
    lines += ["", "## Reading", "", *_reading(results), ""]
    return "\n".join(lines)


def _reading(results: list[RunResult]) -> list[str]:
    s = summary(results)
    by_motion: dict[str, list[float]] = {}
    for r in results:
        by_motion.setdefault(r.motion, []).append(r.ratio("NL"))
    per_motion = ", ".join(f"{k} {min(v):.2f}-{max(v):.2f}" for k, v in by_motion.items())
    env_by_motion: dict[str, list[float]] = {}
    for r in results:
        env_by_motion.setdefault(r.motion, []).append(r.ratio(ENVELOPE))
    worst = min(by_motion, key=lambda k: min(by_motion[k]))
    envelope_is_lp = all(abs(r.modes[ENVELOPE].peak_m - r.modes["Lp"].peak_m) <= 1e-12 for r in results)
    env_per_motion = ", ".join(f"{k} {min(v):.2f}-{max(v):.2f}" for k, v in env_by_motion.items())
    return [
        f"- NL predicted / measured peak by motion: {per_motion}. NL falls below the measurement on "
        f"{s['NL']['runs_below_measured']} of {len(results)} runs, by up to {100 * s['NL']['worst_shortfall']:.0f} %.",
        f"- L_p falls below on {s['Lp']['runs_below_measured']} runs (worst {100 * s['Lp']['worst_shortfall']:.0f} %) "
        f"and over-predicts up to {100 * (s['Lp']['max_ratio'] - 1):.0f} %: its height gain is "
        f"4/xi^2 = {4 / slosh.XI_11**2:.3f} times NL's and it adds the forced vortex R^2 thd^2/(4g) "
        f"(largest per run {min(r.vortex_max_m for r in results) * 1e3:.1f}-{max(r.vortex_max_m for r in results) * 1e3:.1f} mm).",
        f"- The envelope falls below on {s[ENVELOPE]['runs_below_measured']} runs "
        f"(worst {100 * s[ENVELOPE]['worst_shortfall']:.0f} %); by motion {env_per_motion}. "
        + ("On every run it equals L_p at the peak. " if envelope_is_lp else "")
        + f"It is the conservative choice where NL under-predicts most ({worst}: "
        f"{MOTION_KINDS.get(worst, worst)}), at the price of L_p's over-prediction elsewhere.",
        "- Caveats (data/validation/README.txt): commanded, not executed, motions; one highest-point height "
        "with noise, drift and spikes; values below about 3 mm are at the noise floor.",
    ]


def write_report(path: Path = DOC_PATH) -> Path:
    """Compute the table and write it to `path` (docs/VALIDATION.md)."""
    results = validation_table()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(render(results))
    return path


if __name__ == "__main__":
    print(write_report())
