"""Tray motions given as samples: a quintic spline through them, at rest outside the samples.

`SampledMotion` implements the `TrayMotion` protocol of `sloshplan.stages.artifacts` from samples
of the tray pose (t_s, x_m, y_m, z_m, theta_rad); `read_motion_csv` reads and validates the
`MOTION.csv` file of `sloshplan simulate` (../shared/CONTRACT.md).
"""

from __future__ import annotations

import logging
import math
import re
from array import array
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Iterator

import numpy as np
from scipy.interpolate import BSpline, make_interp_spline

from sloshplan.arrays import freeze_fields
from sloshplan.errors import InputFileError
from sloshplan.inputs import MOTION_FILE_MAX_BYTES, decode_text, read_input
from sloshplan.stages.artifacts import TrayState

logger = logging.getLogger(__name__)

MOTION_COLUMNS = ("t_s", "x_m", "y_m", "z_m", "theta_rad")
"""The header of a tray-motion CSV, in this order."""

SPLINE_DEGREE = 5
MIN_SAMPLES = SPLINE_DEGREE + 1
"""A quintic spline needs at least six samples."""

END_SPEED_WARN_M_S = 1e-3
"""Warn when the samples' end speed (finite difference) exceeds this: the spline forces rest there."""


@dataclass(frozen=True)
class SampledMotion:
    """Tray pose from samples: quintic interpolating spline, clamped to rest at both ends.

    Each channel (x, y, z, theta) is a degree-5 spline through the samples with zero first and
    second derivatives at the first and last sample, so velocity and acceleration are continuous
    when the tray is taken at rest outside [t_s[0], t_s[-1]] (position held, derivatives 0).
    Derivatives are the spline's analytic ones, not finite differences.
    """

    t_s: np.ndarray  # (k,) strictly increasing, t_s[0] >= 0
    r_m: np.ndarray  # (k, 3) tray origin O' in world
    theta_rad: np.ndarray  # (k,) yaw about world z
    source: str = ""

    def __post_init__(self) -> None:
        freeze_fields(self, t_s=(None,), r_m=(None, 3), theta_rad=(None,))
        k = self.t_s.size
        if k < MIN_SAMPLES:
            raise ValueError(f"SampledMotion: need at least {MIN_SAMPLES} samples, got {k}")
        if self.r_m.shape[0] != k or self.theta_rad.size != k:
            raise ValueError("SampledMotion: t_s, r_m and theta_rad must have the same number of rows")
        if not np.all(np.diff(self.t_s) > 0):
            raise ValueError("SampledMotion: t_s must be strictly increasing")
        if self.t_s[0] < 0:
            raise ValueError("SampledMotion: t_s must start at or after 0")
        for name, values in (("position", self.r_m), ("yaw", self.theta_rad[:, None])):
            dt = self.t_s[1] - self.t_s[0], self.t_s[-1] - self.t_s[-2]
            v0 = np.linalg.norm(values[1] - values[0]) / dt[0]
            v1 = np.linalg.norm(values[-1] - values[-2]) / dt[1]
            if max(v0, v1) > END_SPEED_WARN_M_S:
                logger.warning("%s: %s samples do not start and end at rest (end rate %.3g); "
                               "the spline brings the tray to rest within one sample",
                               self.source or "motion", name, max(v0, v1))

    @property
    def t_start_s(self) -> float:
        return float(self.t_s[0])

    @property
    def t_end_s(self) -> float:
        return float(self.t_s[-1])

    @cached_property
    def _splines(self) -> tuple[BSpline, BSpline, BSpline]:
        values = np.column_stack([self.r_m, self.theta_rad])
        rest = [(1, np.zeros(4)), (2, np.zeros(4))]
        spline = make_interp_spline(np.asarray(self.t_s), values, k=SPLINE_DEGREE, bc_type=(rest, rest))
        return spline, spline.derivative(1), spline.derivative(2)

    def state(self, t_s: np.ndarray) -> TrayState:
        """Pose and derivatives at `t_s` (s); at rest before the first and after the last sample."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        tc = np.clip(t, self.t_s[0], self.t_s[-1])
        inside = ((t >= self.t_s[0]) & (t <= self.t_s[-1]))[:, None]
        p0, p1, p2 = self._splines
        pos = p0(tc)
        vel = np.where(inside, p1(tc), 0.0)
        acc = np.where(inside, p2(tc), 0.0)
        return TrayState(t_s=t, r_m=pos[:, :3], rd_m_s=vel[:, :3], rdd_m_s2=acc[:, :3],
                         theta_rad=pos[:, 3], thd_rad_s=vel[:, 3], thdd_rad_s2=acc[:, 3])


def _fail(path: Path | str, problem: str) -> InputFileError:
    return InputFileError(f"{path}: {problem}", file=str(path))


_LINE = re.compile(r"[^\r\n]*(?:\r\n|\r|\n|$)")


def _lines(text: str) -> Iterator[str]:
    """The lines of `text` (ended by \\n, \\r\\n or \\r) one at a time: a long log is never
    copied into a list of lines."""
    for match in _LINE.finditer(text):
        if match.end() > match.start():
            yield match.group()


def read_motion_csv(path: Path | str) -> SampledMotion:
    """Read a tray-motion CSV (header `t_s,x_m,y_m,z_m,theta_rad`) into a `SampledMotion`.

    Raises InputFileError with one line naming the file and the problem (missing or extra column,
    non-numeric or non-finite value, time not strictly increasing, fewer than six rows).
    """
    path = Path(path)
    text = decode_text(read_input(path, max_bytes=MOTION_FILE_MAX_BYTES, what="tray-motion CSV"), path,
                       what="tray-motion CSV")
    lines = _lines(text)
    header = next(lines, "")
    if not header.strip():
        raise _fail(path, f"empty file; expected the header {','.join(MOTION_COLUMNS)}")
    names = [name.strip() for name in header.split(",")]
    expected = list(MOTION_COLUMNS)
    if names != expected:
        missing = [n for n in expected if n not in names]
        extra = [n for n in names if n not in expected]
        if missing:
            problem = f"missing column {', '.join(missing)}"
        elif extra:
            problem = f"unexpected column {', '.join(repr(n) for n in extra)}"
        else:
            problem = "columns out of order"
        raise _fail(path, f"{problem} (the header must be {','.join(MOTION_COLUMNS)})")
    flat = array("d")  # 8 bytes a value, where a list of float objects takes about 40
    last_t = -math.inf
    for line_no, line in enumerate(lines, start=2):
        if not line.strip():
            continue
        fields = line.split(",")
        if len(fields) != len(MOTION_COLUMNS):
            raise _fail(path, f"line {line_no}: expected {len(MOTION_COLUMNS)} values, got {len(fields)}")
        values = []
        for name, field in zip(MOTION_COLUMNS, fields):
            try:
                value = float(field)
            except ValueError:
                raise _fail(path, f"line {line_no}: {name} is not a number ({field.strip()!r})") from None
            if not math.isfinite(value):
                raise _fail(path, f"line {line_no}: {name} is not finite ({field.strip()})")
            values.append(value)
        if values[0] <= last_t:
            raise _fail(path, f"line {line_no}: t_s not increasing ({values[0]:g} after {last_t:g})")
        if not flat and values[0] < 0:
            raise _fail(path, f"line {line_no}: t_s must start at or after 0 (got {values[0]:g})")
        last_t = values[0]
        flat.extend(values)
    n_rows = len(flat) // len(MOTION_COLUMNS)
    if n_rows < MIN_SAMPLES:
        raise _fail(path, f"{n_rows} data rows; need at least {MIN_SAMPLES} (quintic spline)")
    data = np.frombuffer(flat, dtype=float).reshape(n_rows, len(MOTION_COLUMNS)).copy()
    logger.info("%s: %d samples over %.3f s", path, data.shape[0], data[-1, 0] - data[0, 0])
    return SampledMotion(t_s=data[:, 0], r_m=data[:, 1:4], theta_rad=data[:, 4], source=str(path))
