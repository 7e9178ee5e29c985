"""Export stage: a verified plan -> files (CSV, controller files, report, MCAP log, plots).

One pure function, `export_plan(outdir, plan) -> ExportManifest`. Everything is written into a
temporary folder next to OUTDIR and renamed over it at the end, so a failed or interrupted export
never leaves a half-written OUTDIR. A plan whose verification did not pass, or whose resampled
joint trajectory breaks a joint limit, raises `VerificationError` and nothing is written.

Units: SI and radians in every file except the controller file when `controller_units="deg"`
(converted here, at the edge, together with the joint offsets).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import fcntl
import json
import logging
import math
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from sloshplan import budget
from sloshplan.arrays import frozen_mapping
from sloshplan.errors import SceneError, VerificationError
from sloshplan.outputs import make_public
from sloshplan.stages.artifacts import (ContainerSpec, GeometricPath, PathMotion, RobotPath, TimeLaw, TrayMotion,
                                        TrayLayout, Verification)

logger = logging.getLogger(__name__)

LIMIT_TOL_REL = 1.0e-6
"""Relative slack on joint limits in the post-resampling re-check (round-off only)."""

IK_BRANCH_TOL_RAD = 1.0e-3
"""IK on the export grid may move a joint this far from the planned q(s) (rad); more = a branch jump,
or samples of q(s) too coarse for the path there (`_ik_jump_error` tells which)."""
IK_STEP_TOL_RAD = 0.05
"""Largest joint change between consecutive samples of IK along a motion (a branch change beyond)."""

TIME_EPS_S = 1.0e-9
"""Two sample times closer than this are the same sample (s)."""

TIME_FMT = "%.17g"
"""Times in the CSV files round-trip exactly (the last row is t_end to the bit)."""
VALUE_FMT = "%.12g"
"""Positions (m) and angles (rad) in the CSV files: 12 significant digits."""
CONTROLLER_FMT = "%.10g"
"""Joint values in the controller file (the peer project's precision)."""

REPORT_MARKER = "report.json"
"""An existing OUTDIR is replaced only if it is empty or holds this file (a sloshplan output)."""

PARTIAL_LOCK = ".sloshplan-writing"
"""Inside a `.NAME.partial-*` folder: the file its writer holds an exclusive flock on until the
folder is renamed into place. A partial folder whose lock nobody holds is stale (its writer was
killed) and the next run into the same OUTDIR removes it."""


# ---------------------------------------------------------------------------------------------
# What goes in: the plan and the export options
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ExportOptions:
    """How the plan is written (scene key `export`)."""

    rate_hz: float = 500.0
    controller_units: str = "rad"  # rad | deg (controller file only)
    hold_s: float = 1.0  # start pose held this long before the motion (controller file)
    joint_offsets_rad: tuple[float, ...] | None = None  # added to the controller's joints
    plots: bool = True
    mcap: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError("rate_hz must be positive")
        if self.controller_units not in ("rad", "deg"):
            raise ValueError("controller_units must be 'rad' or 'deg'")
        if not (math.isfinite(self.hold_s) and self.hold_s >= 0):
            raise ValueError("hold_s must be >= 0")
        hold_rows = self.hold_s * self.rate_hz
        if abs(hold_rows - round(hold_rows)) > 1e-6:
            raise ValueError("hold_s * rate_hz must be a whole number of samples")
        if self.joint_offsets_rad is not None:
            object.__setattr__(self, "joint_offsets_rad", tuple(float(v) for v in self.joint_offsets_rad))

    @property
    def hold_rows(self) -> int:
        return int(round(self.hold_s * self.rate_hz))

    @classmethod
    def from_scene_export(cls, export: Any) -> "ExportOptions":
        """From a scene's `export` section (any object with the same attribute names)."""
        if export is None:
            return cls()
        offsets = getattr(export, "joint_offsets_rad", None)
        return cls(rate_hz=float(getattr(export, "rate_hz", 500.0)),
                   controller_units=str(getattr(export, "controller_units", "rad")),
                   hold_s=float(getattr(export, "hold_s", 1.0)),
                   joint_offsets_rad=None if offsets is None else tuple(offsets),
                   plots=bool(getattr(export, "plots", True)),
                   mcap=bool(getattr(export, "mcap", True)))


@dataclass(frozen=True)
class Plan:
    """Everything the exports are built from (artifacts only; no scene, no pipeline objects).

    `stages` holds one mapping per pipeline stage: {name, wall_s, status, diagnostics}.
    `robot` is a `sloshplan.robot.Robot` (or None for a free tray) and needs `robot_path`.
    """

    scene_name: str
    path: GeometricPath
    law: TimeLaw
    verification: Verification
    tray: TrayLayout
    options: ExportOptions = field(default_factory=ExportOptions)
    container: ContainerSpec | None = None
    robot: Any = None
    robot_path: RobotPath | None = None
    stages: tuple[Mapping[str, Any], ...] = ()
    solve_time_s: float | None = None
    rounds: int | None = None
    history: tuple[Mapping[str, Any], ...] = ()
    baselines: Mapping[str, Any] = field(default_factory=dict)
    start_time_ns: int = 0  # MCAP log time of t = 0 (ns since the epoch)
    extra: Mapping[str, Any] = field(default_factory=dict)  # merged into report.json
    friction: Any = None  # FrictionCheck of the plan (loosely placed containers), else None
    # A motion not on `path` (point-to-point: the optimizer shaped the path); `path` and `law`
    # then stay the spline plan it started from (plots and MCAP show both).
    tray_motion: TrayMotion | None = None
    volumes: tuple[tuple[tuple[float, float, float], Any], ...] = ()  # (centre, radius or [hx, hy, hz])

    def __post_init__(self) -> None:
        object.__setattr__(self, "stages", tuple(frozen_mapping(s) for s in self.stages))
        object.__setattr__(self, "history", tuple(self.history))
        object.__setattr__(self, "baselines", frozen_mapping(self.baselines))
        object.__setattr__(self, "extra", frozen_mapping(self.extra))
        if (self.robot is None) != (self.robot_path is None):
            raise ValueError("Plan: robot and robot_path go together")

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(self.robot_path.joint_names) if self.robot_path is not None else ()

    @property
    def motion(self) -> TrayMotion:
        """The exported tray motion."""
        return self.tray_motion if self.tray_motion is not None else PathMotion(self.path, self.law)

    @property
    def t_end_s(self) -> float:
        return float(self.motion.t_end_s)


@dataclass(frozen=True)
class ExportManifest:
    """What was written: files relative to `outdir`, row and message counts, joint margins."""

    outdir: Path
    files: tuple[str, ...]
    rows: Mapping[str, int]
    mcap_messages: Mapping[str, int]
    joint_peaks: Mapping[str, Any]


# ---------------------------------------------------------------------------------------------
# Atomic output folder
# ---------------------------------------------------------------------------------------------


def check_outdir(outdir: Path) -> None:
    """Raise SceneError unless OUTDIR may be (re)written: absent, empty, or a sloshplan output."""
    outdir = Path(outdir)
    if not outdir.exists():
        return
    if not outdir.is_dir():
        raise SceneError(f"output folder {outdir} exists and is not a folder", key="OUTDIR", file=str(outdir))
    if any(outdir.iterdir()) and not (outdir / REPORT_MARKER).is_file():
        raise SceneError(f"output folder {outdir} is not empty and is not a sloshplan output "
                         f"(no {REPORT_MARKER}); choose another -o", key="OUTDIR", file=str(outdir))


@contextlib.contextmanager
def _folder_lock(folder: Path) -> Iterator[None]:
    """An exclusive flock on `folder` itself (serializes creating, cleaning and swapping the
    partial folders of the outputs in it); a file system without flock gets no lock."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        yield
        return
    try:
        with contextlib.suppress(OSError):
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def _partial_prefix(outdir: Path) -> str:
    return f".{outdir.name}.partial-"


def remove_stale_partials(outdir: Path) -> list[Path]:
    """Remove the `.NAME.partial-*` and `.NAME.old-*` folders next to `outdir` that no live run
    is writing (see PARTIAL_LOCK). Call with the parent folder locked. Returns what was removed."""
    outdir = Path(outdir)
    removed = []
    candidates = list(outdir.parent.glob(_partial_prefix(outdir) + "*")) + list(outdir.parent.glob(
        f".{outdir.name}.old-*"))
    for folder in sorted(candidates):
        if not folder.is_dir() or folder.is_symlink():
            continue
        try:
            fd = os.open(folder / PARTIAL_LOCK, os.O_RDWR)
        except OSError:
            fd = None  # no lock file: under the parent's lock, nobody is creating or swapping it
        try:
            if fd is not None:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:
                    continue  # a live run holds it
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
        finally:
            if fd is not None:
                os.close(fd)
    if removed:
        logger.info("removed %d stale partial folder(s) of %s", len(removed), outdir)
    return removed


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def _swap_into_place(tmp: Path, outdir: Path) -> None:
    """Put the complete folder `tmp` at `outdir`; the old output (if any) is removed. At every
    instant `outdir` is the old complete output or the new one (an exchange where the system has
    one; else two renames, with a crash between them leaving a `.NAME.old-*` folder that the next
    run puts back)."""
    if not outdir.exists():
        os.replace(tmp, outdir)
        return
    if _exchange(tmp, outdir):
        shutil.rmtree(tmp, ignore_errors=True)  # tmp now holds the previous output
        return
    old = Path(tempfile.mkdtemp(prefix=f".{outdir.name}.old-", dir=outdir.parent))
    os.rmdir(old)
    os.replace(outdir, old)
    try:
        os.replace(tmp, outdir)
    except BaseException:
        os.replace(old, outdir)
        raise
    shutil.rmtree(old, ignore_errors=True)


def _restore_interrupted_swap(outdir: Path) -> None:
    """A run killed between the two renames of `_swap_into_place` left OUTDIR missing and the
    previous output as `.NAME.old-*`: put it back."""
    if outdir.exists():
        return
    olds = sorted(outdir.parent.glob(f".{outdir.name}.old-*"))
    for old in olds:
        if (old / REPORT_MARKER).is_file():
            os.replace(old, outdir)
            logger.warning("restored the previous output %s from an interrupted run", outdir)
            return


@contextlib.contextmanager
def atomic_outdir(outdir: Path) -> Iterator[Path]:
    """Yield a temporary folder next to `outdir`; on success it replaces `outdir` by rename.

    On any exception (or KeyboardInterrupt) the temporary folder is removed and `outdir` is left
    as it was. A run killed at any moment leaves OUTDIR as it was or complete, and a
    `.NAME.partial-*` folder that the next run into OUTDIR removes (`remove_stale_partials`).
    Concurrent runs into one OUTDIR each write their own folder; the swaps are serialized, so
    OUTDIR is always one run's complete output.
    """
    outdir = Path(outdir)
    check_outdir(outdir)
    outdir.parent.mkdir(parents=True, exist_ok=True)
    with _folder_lock(outdir.parent):
        _restore_interrupted_swap(outdir)
        remove_stale_partials(outdir)
        tmp = Path(tempfile.mkdtemp(prefix=_partial_prefix(outdir), dir=outdir.parent))
        make_public(tmp)  # the output folder reads as any folder the user makes (mkdtemp's is 0700)
        lock_fd = os.open(tmp / PARTIAL_LOCK, os.O_CREAT | os.O_RDWR, 0o600)
        fcntl.flock(lock_fd, fcntl.LOCK_EX)
    try:
        try:
            yield tmp
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        with _folder_lock(outdir.parent):
            try:
                check_outdir(outdir)  # again: another run may have written it meanwhile
                os.unlink(tmp / PARTIAL_LOCK)
                _swap_into_place(tmp, outdir)
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
    finally:
        os.close(lock_fd)


# ---------------------------------------------------------------------------------------------
# JSON helpers (report.json)
# ---------------------------------------------------------------------------------------------


def jsonable(value: Any) -> Any:
    """Plain JSON types from numpy scalars/arrays, tuples, mappings, paths; NaN/inf -> None."""
    if isinstance(value, Verification):
        return verification_summary(value)
    if isinstance(value, TimeLaw):
        return law_summary(value)
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(float(value)) else None
    if value is None or isinstance(value, str):
        return value
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "__dataclass_fields__"):
        return {k: jsonable(getattr(value, k)) for k in value.__dataclass_fields__}
    return str(value)


def verification_summary(v: Verification) -> dict[str, Any]:
    """The contract's `verify` block of report.json."""
    return {
        "model": v.model,
        "passed": bool(v.passed),
        "eta_limit_m": float(v.eta_limit_m),
        "residual_limit_m": float(v.residual_limit_m),
        "t_end_s": float(v.t_end_s),
        "eta_max_m": float(v.eta_max_m),
        "eta_residual_max_m": float(v.eta_residual_max_m),
        "margin": jsonable(v.margin),
        "containers": [{
            "index": int(c.index),
            "offset_m": [float(c.offset_m[0]), float(c.offset_m[1])],
            "eta_max_m": float(c.eta_max_m),
            "t_peak_s": float(c.t_peak_s),
            "eta_residual_max_m": float(c.eta_residual_max_m),
            "t_residual_peak_s": float(c.t_residual_peak_s),
            "passed": bool(c.passed),
        } for c in v.containers],
        "diagnostics": jsonable(v.diagnostics),
    }


def law_summary(law: TimeLaw) -> dict[str, Any]:
    return {"source": law.source, "status": law.status, "t_end_s": law.t_end_s,
            "n_pieces": int(law.coeffs.shape[1]), "degree": int(law.coeffs.shape[0] - 1),
            "diagnostics": jsonable(law.diagnostics)}


def stages_summary(stages: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """{name: {wall_s, status, diagnostics}} in pipeline order."""
    return {str(s["name"]): {"wall_s": jsonable(s.get("wall_s")), "status": s.get("status"),
                             "diagnostics": jsonable(s.get("diagnostics", {}))} for s in stages}


def write_json(path: Path, payload: Mapping[str, Any]) -> None:
    path.write_text(json.dumps(jsonable(payload), indent=2, allow_nan=False) + "\n")


def plan_report(plan: Plan) -> dict[str, Any]:
    """report.json of a planned, verified motion."""
    report: dict[str, Any] = {
        "scene": plan.scene_name,
        "status": "planned",
        "exit_code": 0,
        "t_end_s": plan.t_end_s,
        "solve_time_s": plan.solve_time_s,
        "rounds": plan.rounds,
        "law": law_summary(plan.law),
        "path": {"kind": plan.path.kind, "length_m": plan.path.length_m, "degree": plan.path.degree,
                 "theta_start_rad": plan.path.theta_start_rad, "theta_end_rad": plan.path.theta_end_rad},
        "stages": stages_summary(plan.stages),
        "verify": verification_summary(plan.verification),
        "history": jsonable(plan.history),
        "baselines": jsonable(plan.baselines),
        "friction": None if plan.friction is None else jsonable(plan.friction.summary()),
    }
    report.update(jsonable(plan.extra))
    return report


# ---------------------------------------------------------------------------------------------
# Sampling
# ---------------------------------------------------------------------------------------------


def time_grid(t_end_s: float, rate_hz: float) -> np.ndarray:
    """t = k / rate for k = 0.. while below t_end, then t_end exactly (last sample)."""
    n_steps = int(math.ceil(t_end_s * rate_hz - TIME_EPS_S * rate_hz))
    t = np.arange(n_steps + 1, dtype=float) / rate_hz
    t[-1] = t_end_s
    return t


@dataclass(frozen=True)
class JointSamples:
    """Joint trajectory on the export grid (URDF convention, rad)."""

    t_s: np.ndarray
    s: np.ndarray
    q_rad: np.ndarray
    qd_rad_s: np.ndarray
    qdd_rad_s2: np.ndarray
    ik_correction_rad: float


def _has_kinematics(robot: Any) -> bool:
    return all(hasattr(robot, m) for m in ("ik_solve", "tray_jacobian", "tray_bias_acceleration"))


def _solve_jacobian(jac: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve J x = rhs per sample (square J: exact; otherwise least squares / minimum norm)."""
    if jac.shape[1] == jac.shape[2]:
        return np.linalg.solve(jac, rhs[..., None])[..., 0]
    return np.einsum("kij,kj->ki", np.linalg.pinv(jac), rhs)


def _joint_rates(robot: Any, q: np.ndarray, twist: np.ndarray, accel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """qd, qdd (K, nj) giving the tray twist and acceleration (K, 6) at each q: the robot's own
    resolution (redundant arms: the derivatives of its nearest-posture IK), else the tray Jacobian."""
    if hasattr(robot, "joint_velocity"):
        qd = np.array([robot.joint_velocity(q[k], twist[k]) for k in range(q.shape[0])]).reshape(q.shape)
        qdd = np.array([robot.joint_acceleration(q[k], qd[k], accel[k]) for k in range(q.shape[0])]).reshape(q.shape)
        return qd, qdd
    jac = np.stack([robot.tray_jacobian(qk) for qk in q])
    qd = _solve_jacobian(jac, twist)
    bias = np.stack([robot.tray_bias_acceleration(q[k], qd[k]) for k in range(q.shape[0])])
    return qd, _solve_jacobian(jac, accel - bias)


def _robot_kinematics(robot: Any, plan: Plan, s: np.ndarray, sd: np.ndarray, sdd: np.ndarray,
                      q_guess: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """q by IK at each sample (seeded by the RobotPath), qd and qdd from the tray Jacobian.

    qd solves J qd = [r'(s) sd; theta' sd e_z] and qdd solves J qdd = [a; alpha] - dJ/dt qd, so
    the exported derivatives are those of the exported positions, not of an interpolation.
    """
    path = plan.path
    r = path.position_m(s)
    th = path.theta_rad(s)
    d1, d2 = path.derivative(s, 1), path.derivative(s, 2)
    k_th = path.dtheta_ds_rad
    twist = np.zeros((s.size, 6))
    twist[:, :3] = d1 * sd[:, None]
    twist[:, 5] = k_th * sd
    accel = np.zeros((s.size, 6))
    accel[:, :3] = d2 * (sd**2)[:, None] + d1 * sdd[:, None]
    accel[:, 5] = k_th * sdd
    q = np.empty_like(q_guess)
    for k in range(s.size):
        res = robot.ik_solve(r[k], float(th[k]), q_guess[k])
        if not res.converged:
            raise VerificationError(f"IK on the export grid did not converge at t-sample {k} (s = {s[k]:.6f}, "
                                    f"pose error {res.error_norm:.3g})", check="ik", s=float(s[k]))
        q[k] = res.q_rad
    qd, qdd = _joint_rates(robot, q, twist, accel)
    jump = np.max(np.abs(q - q_guess), axis=1) if q.size else np.zeros(0)
    if jump.size and jump.max() > IK_BRANCH_TOL_RAD:
        k = int(np.argmax(jump))
        raise _ik_jump_error(robot, plan.robot_path, float(s[k]), r[k], float(th[k]), q[k], float(jump[k]))
    return q, qd, qdd


def _ik_jump_error(robot: Any, rp: RobotPath, s: float, r: np.ndarray, theta: float, q: np.ndarray,
                   jump_rad: float) -> VerificationError:
    """The error of IK at s landing `jump_rad` from q(s): samples too coarse when IK from the
    nearest planned sample lands on the same q (the same branch), else a branch change."""
    i = int(np.argmin(np.abs(np.asarray(rp.s) - s)))
    near = robot.ik_solve(r, theta, np.asarray(rp.q_rad)[i])
    where = f"IK on the export grid left the planned joint path by {jump_rad:.3g} rad at s = {s:.6f}"
    if near.converged and float(np.max(np.abs(near.q_rad - q))) <= IK_BRANCH_TOL_RAD:
        return VerificationError(f"{where}: its {np.asarray(rp.s).size} samples are too coarse for the path there "
                                 f"(raise motion.path_samples)", check="ik", s=s)
    return VerificationError(f"{where} (branch change?)", check="ik", s=s)


def joint_samples(plan: Plan, t_s: np.ndarray) -> JointSamples:
    """q, qd, qdd on the grid (robot plans only).

    With a kinematic robot model: IK at every sample warm-started from the RobotPath's q(s), and
    qd, qdd from the tray Jacobian. Otherwise (a bare RobotPath): q(s) interpolated,
    qd = q'(s) sd, qdd = q''(s) sd^2 + q'(s) sdd.
    """
    rp = plan.robot_path
    assert rp is not None
    if plan.tray_motion is not None:
        return motion_joint_samples(plan.robot, plan.tray_motion, t_s, np.asarray(rp.q_at(0.0)))
    s = np.clip(plan.law.evaluate(t_s, 0), 0.0, 1.0)
    sd = plan.law.evaluate(t_s, 1)
    sdd = plan.law.evaluate(t_s, 2)
    q_guess = np.asarray(rp.q_at(s))
    if _has_kinematics(plan.robot):
        q, qd, qdd = _robot_kinematics(plan.robot, plan, s, sd, sdd, q_guess)
        correction = float(np.max(np.abs(q - q_guess))) if q.size else 0.0
    else:
        dq = np.asarray(rp.dq_ds_at(s))
        d2q = np.asarray(rp.d2q_ds2_at(s))
        q, qd = q_guess, dq * sd[:, None]
        qdd = d2q * (sd**2)[:, None] + dq * sdd[:, None]
        correction = float("nan")
    return JointSamples(t_s=t_s, s=s, q_rad=q, qd_rad_s=qd, qdd_rad_s2=qdd, ik_correction_rad=correction)


def motion_joint_samples(robot: Any, motion: TrayMotion, t_s: np.ndarray, q_start_rad: np.ndarray) -> JointSamples:
    """q by IK along any tray motion (tray upright, each sample seeded by the previous one), qd and
    qdd by the robot's own resolution as in `_robot_kinematics`; `s` is t / t_end. Raises
    VerificationError where IK fails or jumps (a branch change)."""
    st = motion.state(t_s)
    twist = np.zeros((t_s.size, 6))
    twist[:, :3], twist[:, 5] = st.rd_m_s, st.thd_rad_s
    accel = np.zeros((t_s.size, 6))
    accel[:, :3], accel[:, 5] = st.rdd_m_s2, st.thdd_rad_s2
    q = np.empty((t_s.size, robot.n_joints))
    q_prev = np.asarray(q_start_rad, dtype=float)
    # A branch change jumps further than twice the fastest joint could move between samples.
    allowed = IK_STEP_TOL_RAD + 2.0 * float(np.max(robot.qd_max_rad_s)) * np.diff(t_s, prepend=t_s[:1])
    for k in range(t_s.size):
        res = robot.ik_solve(st.r_m[k], float(st.theta_rad[k]), q_prev)
        if not res.converged or np.max(np.abs(res.q_rad - q_prev)) > allowed[k]:
            raise VerificationError(f"IK along the motion failed at t = {t_s[k]:.4f} s (pose error "
                                    f"{res.error_norm:.3g}, converged {res.converged})", check="ik", t_s=float(t_s[k]))
        q[k] = q_prev = res.q_rad
    qd, qdd = _joint_rates(robot, q, twist, accel)
    s = t_s / max(float(motion.t_end_s), 1e-300)
    return JointSamples(t_s=t_s, s=s, q_rad=q, qd_rad_s=qd, qdd_rad_s2=qdd,
                        ik_correction_rad=float(np.max(np.abs(q[0] - q_start_rad))))


def check_joint_limits(js: JointSamples, rp: RobotPath, rate_hz: float) -> dict[str, Any]:
    """Re-check position, velocity, acceleration limits and |dq| per sample <= qd_max / rate.

    Returns the peaks (ratios to the limits, per joint); raises VerificationError on a violation.
    """
    names = rp.joint_names
    qmin, qmax, vmax = (np.asarray(rp.q_min_rad), np.asarray(rp.q_max_rad), np.asarray(rp.qd_max_rad_s))
    amax = None if rp.qdd_max_rad_s2 is None else np.asarray(rp.qdd_max_rad_s2)
    span = np.maximum(qmax - qmin, 1e-12)
    tol = LIMIT_TOL_REL
    problems: list[str] = []

    low = js.q_rad < qmin - tol * span
    high = js.q_rad > qmax + tol * span
    for j in np.flatnonzero((low | high).any(axis=0)):
        k = int(np.flatnonzero(low[:, j] | high[:, j])[0])
        problems.append(f"joint {names[j]} position {js.q_rad[k, j]:.6g} rad outside "
                        f"[{qmin[j]:.6g}, {qmax[j]:.6g}] at t = {js.t_s[k]:.4f} s")
    qd_all = np.abs(js.qd_rad_s) / vmax
    qd_ratio = np.max(qd_all, axis=0)
    for j in np.flatnonzero(qd_ratio > 1 + tol):
        k = int(np.argmax(qd_all[:, j]))
        problems.append(f"joint {names[j]} velocity {qd_ratio[j]:.6f} x its limit at t = {js.t_s[k]:.4f} s "
                        f"(s = {js.s[k]:.4f})")
    # Per-sample step on the fixed-rate controller grid (the last step is shorter than 1/rate).
    step_ratio = (np.max(np.abs(np.diff(js.q_rad, axis=0)), axis=0) * rate_hz / vmax
                  if js.t_s.size > 1 else np.zeros(len(names)))
    for j in np.flatnonzero(step_ratio > 1 + tol):
        problems.append(f"joint {names[j]} step per sample {step_ratio[j]:.6f} x qd_max/rate")
    qdd_ratio = None
    if amax is not None:
        qdd_all = np.abs(js.qdd_rad_s2) / amax
        qdd_ratio = np.max(qdd_all, axis=0)
        for j in np.flatnonzero(qdd_ratio > 1 + tol):
            k = int(np.argmax(qdd_all[:, j]))
            problems.append(f"joint {names[j]} acceleration {qdd_ratio[j]:.6f} x its limit at t = "
                            f"{js.t_s[k]:.4f} s (s = {js.s[k]:.4f})")
    peaks = {"joint_names": list(names), "qd_ratio_max": qd_ratio.tolist(),
             "step_ratio_max": step_ratio.tolist(),
             "qdd_ratio_max": None if qdd_ratio is None else qdd_ratio.tolist(),
             "ik_correction_max_rad": js.ik_correction_rad}
    if problems:
        raise VerificationError("resampled joint trajectory breaks a limit: " + "; ".join(problems[:3]),
                                check="joint_limits", peaks=peaks)
    return peaks


# ---------------------------------------------------------------------------------------------
# Writers
# ---------------------------------------------------------------------------------------------


def _write_csv(path: Path, header: Sequence[str], columns: Sequence[np.ndarray]) -> int:
    data = np.column_stack([np.asarray(c, dtype=float) for c in columns])
    fmt = [TIME_FMT] + [VALUE_FMT] * (data.shape[1] - 1)
    np.savetxt(path, data, delimiter=",", header=",".join(header), comments="", fmt=fmt)
    return int(data.shape[0])


def write_tray_csv(path: Path, plan: Plan, t_s: np.ndarray) -> int:
    st = plan.motion.state(t_s)
    return _write_csv(path, ["t_s", "x_m", "y_m", "z_m", "theta_rad"],
                      [t_s, st.r_m[:, 0], st.r_m[:, 1], st.r_m[:, 2], st.theta_rad])


def _controller_joints(q_rad: np.ndarray, options: ExportOptions) -> np.ndarray:
    q = np.array(q_rad, dtype=float)
    if options.joint_offsets_rad is not None:
        if len(options.joint_offsets_rad) != q.shape[1]:
            raise SceneError(f"export.joint_offsets_rad: {len(options.joint_offsets_rad)} values for "
                             f"{q.shape[1]} joints", key="export.joint_offsets_rad")
        q = q + np.asarray(options.joint_offsets_rad)
    return q


def write_controller_file(path: Path, js: JointSamples, options: ExportOptions) -> int:
    """Comau streaming file: one row per 1/rate, `;`-separated, no header, hold then motion.

    Rows: hold_s * rate rows of the start pose, then the motion at k / rate, k = 0..K with
    K / rate the first sample at or after t_end (the pose there is the goal, at rest), i.e.
    rate * (hold_s + t_end) + 1 rows, rounded up.
    """
    q = _controller_joints(js.q_rad, options)
    if options.controller_units == "deg":
        q = np.degrees(q)
    rows = np.vstack([np.repeat(q[:1], options.hold_rows, axis=0), q])
    np.savetxt(path, rows, delimiter=";", fmt=CONTROLLER_FMT)
    return int(rows.shape[0])


def _duration(t: float) -> tuple[int, int]:
    sec = int(math.floor(t))
    nanosec = int(round((t - sec) * 1e9))
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return sec, nanosec


def _yaml_list(values: np.ndarray) -> str:
    return "[" + ", ".join(repr(float(v)) for v in values) + "]"


def write_joint_trajectory(path: Path, js: JointSamples, names: Sequence[str], options: ExportOptions) -> int:
    """ROS trajectory_msgs/JointTrajectory as YAML (rad, rad/s, rad/s^2; motion only, no hold)."""
    q = _controller_joints(js.q_rad, options)
    stamps = [_duration(float(t)) for t in js.t_s]
    ns = [s * 1_000_000_000 + n for s, n in stamps]
    if any(b <= a for a, b in zip(ns[:-1], ns[1:])):
        raise VerificationError("JointTrajectory: time_from_start not strictly increasing", check="time")
    lines = ["# trajectory_msgs/JointTrajectory (ROS 2 field names), written by sloshplan",
             "header:", "  stamp: {sec: 0, nanosec: 0}", "  frame_id: ''",
             "joint_names: [" + ", ".join(json.dumps(n) for n in names) + "]", "points:"]
    for k, (sec, nanosec) in enumerate(stamps):
        lines.append(f"- positions: {_yaml_list(q[k])}")
        lines.append(f"  velocities: {_yaml_list(js.qd_rad_s[k])}")
        lines.append(f"  accelerations: {_yaml_list(js.qdd_rad_s2[k])}")
        lines.append("  effort: []")
        lines.append(f"  time_from_start: {{sec: {sec}, nanosec: {nanosec}}}")
    path.write_text("\n".join(lines) + "\n")
    return len(stamps)


def safe_name(name: str) -> str:
    """A file-name-safe form of a scene name."""
    keep = "".join(c if (c.isalnum() or c in "-_.") else "_" for c in name).strip("._")
    return keep or "plan"


# ---------------------------------------------------------------------------------------------
# The stage
# ---------------------------------------------------------------------------------------------


def _plot_job(outdir: Path, plan: Any, js: Any) -> Any:
    """The plan's figures, started now (`stages.plots.PlotJob`: a forked child draws most of them
    while the other files are written); imported here, for the start-up of commands that export
    nothing."""
    from sloshplan.stages.plots import PlotJob

    return PlotJob(outdir, plan, js)


def export_plan(outdir: Path, plan: Plan) -> ExportManifest:
    """Write the verified plan into OUTDIR atomically; return what was written.

    Raises VerificationError (nothing written) if the plan's verification did not pass or the
    resampled joint trajectory breaks a joint limit; SceneError if OUTDIR may not be replaced.
    """
    outdir = Path(outdir)
    t_start = time.perf_counter()
    if not plan.verification.passed:
        raise VerificationError(
            f"sloshing check ({plan.verification.model}) failed: peak {plan.verification.eta_max_m * 1e3:.3f} mm, "
            f"residual {plan.verification.eta_residual_max_m * 1e3:.3f} mm for limits "
            f"{plan.verification.eta_limit_m * 1e3:.3f} / {plan.verification.residual_limit_m * 1e3:.3f} mm; "
            "nothing exported", verification=plan.verification)
    opts = plan.options
    samples = opts.rate_hz * (plan.t_end_s + opts.hold_s)
    budget.require_memory(budget.export_bytes(samples, len(plan.joint_names), mcap=opts.mcap, plots=opts.plots),
                          what=f"the export of {samples:,.0f} samples (t_end {plan.t_end_s:.4g} s at "
                               f"{opts.rate_hz:g} Hz)", key="export.rate_hz")
    t = time_grid(plan.t_end_s, opts.rate_hz)

    # Everything that can fail on the numbers is computed before any file is written.
    js = peaks = None
    if plan.robot_path is not None:
        js = joint_samples(plan, t)
        peaks = check_joint_limits(js, plan.robot_path, opts.rate_hz)
        if opts.joint_offsets_rad is not None:
            _controller_joints(js.q_rad[:1], opts)

    rows: dict[str, int] = {}
    files: list[str] = []
    mcap_counts: dict[str, int] = {}
    with atomic_outdir(outdir) as tmp, contextlib.ExitStack() as figures:
        plots = figures.enter_context(_plot_job(tmp / "plots", plan, js)) if opts.plots else None
        rows["tray.csv"] = write_tray_csv(tmp / "tray.csv", plan, t)
        files.append("tray.csv")
        if js is not None:
            names = plan.joint_names
            rows["joints.csv"] = _write_csv(tmp / "joints.csv", ["t_s", *names],
                                            [t, *[js.q_rad[:, j] for j in range(len(names))]])
            files.append("joints.csv")
            (tmp / "controller").mkdir()
            ctrl = f"controller/{safe_name(plan.scene_name)}_joints.txt"
            rows[ctrl] = write_controller_file(tmp / ctrl, js, opts)
            rows["controller/joint_trajectory.yaml"] = write_joint_trajectory(
                tmp / "controller/joint_trajectory.yaml", js, names, opts)
            files += [ctrl, "controller/joint_trajectory.yaml"]
        if opts.mcap:
            from sloshplan.stages.export_mcap import write_mcap

            mcap_counts = write_mcap(tmp / "run.mcap", plan, t, js)
            files.append("run.mcap")
        if plots is not None:
            files += [f"plots/{p}" for p in plots.finish()]
        report = plan_report(plan)
        report["stages"]["export"] = {"wall_s": time.perf_counter() - t_start, "status": "ok",
                                      "diagnostics": {"files": len(files) + 1}}
        report["export"] = {
            "rate_hz": opts.rate_hz, "hold_s": opts.hold_s, "controller_units": opts.controller_units,
            "joint_offsets_rad": opts.joint_offsets_rad, "rows": rows, "mcap_messages": mcap_counts,
            "joint_peaks": peaks, "files": sorted(files + [REPORT_MARKER]),
        }
        write_json(tmp / REPORT_MARKER, report)
        files.append(REPORT_MARKER)
    logger.info("exported %s into %s (%d files)", plan.scene_name, outdir, len(files))
    return ExportManifest(outdir=outdir, files=tuple(sorted(files)), rows=frozen_mapping(rows),
                          mcap_messages=frozen_mapping(mcap_counts), joint_peaks=frozen_mapping(peaks))
