"""`simulate_file` (sloshplan simulate): CSV in, heights out; bad input fails early, writes nothing."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from sloshplan.errors import InputFileError, SceneError
from sloshplan.pipeline.simulate import parse_offsets, simulate_file
from sloshplan.stages import slosh
from sloshplan.stages.artifacts import TrayLayout
from sloshplan.stages.motion import read_motion_csv
from sloshplan.stages.verify import simulate

HEADER = "t_s,x_m,y_m,z_m,theta_rad"
SAME_AS_STAGE_M = 1e-9  # the CSV holds 10 significant digits


def motion_rows(t_end_s: float = 1.0, rate_hz: float = 100.0) -> np.ndarray:
    """A smooth rest-to-rest move: 0.2 m along x and y, yaw 0 -> pi/2."""
    t = np.arange(0.0, t_end_s + 0.5 / rate_hz, 1.0 / rate_hz)
    tau = t / t_end_s
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    return np.column_stack([t, 0.2 * s, 0.1 * s, np.zeros_like(t), 0.5 * math.pi * s])


def write_csv(path: Path, rows: np.ndarray | None = None, header: str = HEADER) -> Path:
    rows = motion_rows() if rows is None else rows
    lines = [header] + [",".join(f"{v:.10f}" for v in r) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_simulate_file_writes_one_column_per_container(tmp_path):
    motion = write_csv(tmp_path / "motion.csv")
    out = simulate_file(motion, radius_m=0.035, fill_height_m=0.04, offsets_m=[(-0.045, 0.0), (0.045, 0.0)],
                        model="NL", out_csv=tmp_path / "out" / "eta.csv")
    lines = out.read_text().splitlines()
    assert lines[0] == "t_s,eta_0_m,eta_1_m"
    data = np.loadtxt(out, delimiter=",", skiprows=1)
    assert data.shape[1] == 3
    assert data[0, 0] == 0.0 and data[-1, 0] >= 1.0 + 3.0 - 1e-9
    assert np.all(np.diff(data[:, 0]) > 0)
    # The same numbers as the stage itself gives.
    sim = simulate(read_motion_csv(motion), TrayLayout(np.array([(-0.045, 0.0), (0.045, 0.0)])),
                   slosh.container_constants(0.035, 0.04), model="NL", error_estimate=False)
    assert np.max(np.abs(data[:, 1:] - sim.eta_m[::2])) <= SAME_AS_STAGE_M
    assert np.max(data[:, 1:]) > 1e-3
    assert not list((tmp_path / "out").glob(".*tmp"))  # no temporary file left behind


@pytest.mark.parametrize("model", ["L", "Lp", "NLp", "Lvd", "NLvd", "envelope", "l_p"])
def test_every_model_runs(tmp_path, model):
    motion = write_csv(tmp_path / "motion.csv")
    out = simulate_file(motion, radius_m=0.049, fill_height_m=0.08, model=model, out_csv=tmp_path / "eta.csv")
    data = np.loadtxt(out, delimiter=",", skiprows=1)
    assert data.shape[1] == 2 and np.all(np.isfinite(data)) and np.max(data[:, 1]) > 0


def _rows_with(change) -> np.ndarray:
    rows = motion_rows()
    change(rows)
    return rows


BAD_FILES = {
    "missing column": (HEADER.replace(",theta_rad", ""), None, "missing column theta_rad"),
    "extra column": (HEADER + ",junk", None, "unexpected column 'junk'"),
    "renamed column": (HEADER.replace("x_m", "x_mm"), None, "missing column x_m"),
    "time not increasing": (HEADER, _rows_with(lambda r: r.__setitem__((17, 0), r[16, 0])), "line 19: t_s not increasing"),
    "NaN": (HEADER, _rows_with(lambda r: r.__setitem__((5, 2), np.nan)), "line 7: y_m is not finite"),
    "inf": (HEADER, _rows_with(lambda r: r.__setitem__((5, 4), np.inf)), "line 7: theta_rad is not finite"),
    "too few rows": (HEADER, motion_rows()[:4], "4 data rows; need at least 6"),
}


@pytest.mark.parametrize("case", list(BAD_FILES))
def test_bad_motion_csv_raises_one_line_and_writes_nothing(tmp_path, case):
    header, rows, expected = BAD_FILES[case]
    motion = write_csv(tmp_path / "motion.csv", rows, header)
    out = tmp_path / "eta.csv"
    with pytest.raises(InputFileError) as info:
        simulate_file(motion, radius_m=0.035, fill_height_m=0.04, out_csv=out)
    message = info.value.one_line()
    assert expected in message and "motion.csv" in message
    assert "\n" not in str(info.value)
    assert info.value.exit_code == 2
    assert not out.exists() and list(tmp_path.iterdir()) == [motion]


def test_non_numeric_value_and_missing_file(tmp_path):
    motion = tmp_path / "motion.csv"
    rows = [f"{0.1 * k:.1f},0,0,0,0" for k in range(8)]
    rows[3] = "0.3,abc,0,0,0"
    motion.write_text(HEADER + "\n" + "\n".join(rows) + "\n")
    with pytest.raises(InputFileError, match=r"line 5: x_m is not a number \('abc'\)"):
        read_motion_csv(motion)
    with pytest.raises(InputFileError, match="no such tray-motion CSV"):
        read_motion_csv(tmp_path / "absent.csv")
    motion.write_text("")
    with pytest.raises(InputFileError, match="empty file"):
        read_motion_csv(motion)


def test_bad_input_leaves_an_existing_output_untouched(tmp_path):
    out = tmp_path / "eta.csv"
    out.write_text("previous result\n")
    motion = write_csv(tmp_path / "motion.csv", _rows_with(lambda r: r.__setitem__((3, 1), np.nan)))
    with pytest.raises(InputFileError):
        simulate_file(motion, radius_m=0.035, fill_height_m=0.04, out_csv=out)
    assert out.read_text() == "previous result\n"


@pytest.mark.parametrize("kwargs, key, text", [
    ({"radius_m": 0.0}, "--radius-m", "must be positive"),
    ({"radius_m": -0.01}, "--radius-m", "must be positive"),
    ({"fill_height_m": float("nan")}, "--fill-height-m", "must be positive"),
    ({"model": "XL"}, "--model", "choose one of L, NL, Lp, NLp, Lvd, NLvd, envelope"),
    # the scene's ranges (a 1 nm radius overflowed sinh in the damping: an internal error before)
    ({"radius_m": 1e-9, "fill_height_m": 1e9}, "--fill-height-m", "must be <= 2 (got 1000000000.0)"),
    ({"radius_m": 1e-9}, "--radius-m", "1e-09 m is below 1 mm"),
    ({"radius_m": 1.5}, "--radius-m", "must be <= 1"),
    ({"density_kg_m3": 1e6}, "density_kg_m3", "must be <= 30000"),
])
def test_bad_arguments(tmp_path, kwargs, key, text):
    motion = write_csv(tmp_path / "motion.csv")
    args = {"radius_m": 0.035, "fill_height_m": 0.04, "out_csv": tmp_path / "eta.csv"} | kwargs
    with pytest.raises(SceneError) as info:
        simulate_file(motion, **args)
    assert info.value.key == key and text in info.value.one_line()
    assert not (tmp_path / "eta.csv").exists()


def test_parse_offsets():
    assert parse_offsets("0.1,0;-0.1,0.05") == [(0.1, 0.0), (-0.1, 0.05)]
    assert parse_offsets(" 0 , 0 ;") == [(0.0, 0.0)]
    for junk in ("", "0.1", "0.1,0;abc,1", "1,2,3", "nan,0", "0.1,0;;0.2,0", "1e308,0", "0,5.001"):
        with pytest.raises(SceneError) as info:
            parse_offsets(junk)
        assert info.value.key == "--offsets-m" and "\n" not in info.value.one_line()


@pytest.mark.parametrize("model", ["NL", "envelope"])
def test_a_motion_the_model_runs_away_on_is_bad_input_naming_the_file(tmp_path, model):
    """Samples that jump up to 80 cm in 10 ms, down as well as sideways (accelerations of the order of
    1e4 m/s^2, the effective gravity turned over): the model's heights leave the floats; a one-line
    error naming the file, and nothing written."""
    rows = np.array([[0.1, -0.045761, -0.024432, -0.007592, -0.037561],
                     [0.11, 0.032391, 0.035729, -0.015545, -0.043562],
                     [0.111, -0.015951, 0.019550, -0.047457, -0.047802],
                     [0.112, -0.047341, 0.030491, -0.005946, 0.012470],
                     [1.112, 0.316337, -0.452260, 0.314444, -0.042766],
                     [1.122, 0.076226, 0.339449, -0.266041, 0.135697]])
    motion = write_csv(tmp_path / "jumps.csv", rows)
    out = tmp_path / "eta.csv"
    with pytest.raises(InputFileError) as err:
        simulate_file(motion, radius_m=0.03, fill_height_m=0.05, model=model, out_csv=out)
    assert "jumps.csv" in str(err.value) and "diverges" in str(err.value) and err.value.exit_code == 2
    assert not out.exists() and not list(tmp_path.glob(".*tmp"))
