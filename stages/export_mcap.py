"""The run log as MCAP (JSON messages with JSON schemas Foxglove renders), validated on read-back.

Topics (log time = plan.start_time_ns + trajectory time):
- `/tray/pose`   foxglove.PoseInFrame   tray frame O' in `world`, one per export sample
- `/tf`          foxglove.FrameTransform world -> tray, one per export sample
- `/joint_states` sloshplan.JointState  name, position (rad), velocity (rad/s) (robot plans only)
- `/slosh/eta`   sloshplan.SloshHeights every container's height and the limits, on the
                 verification's samples (motion and rest after it) thinned to about rate_hz
- `/path`        foxglove.SceneUpdate   the path as a line strip, once
- `/tray/containers` foxglove.SceneUpdate the containers as cylinders in the tray frame, once
- `/log`         foxglove.Log           one entry per pipeline stage, then the verification
"""

from __future__ import annotations

import json
import logging
import math
from collections import Counter
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from sloshplan.errors import SloshplanError

logger = logging.getLogger(__name__)

PATH_POINTS = 300
"""Points of the path's line strip in `/path`."""

_TIME = {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                          "nsec": {"type": "integer", "minimum": 0}}}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}}
_NUMS = {"type": "array", "items": {"type": "number"}}

SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.PoseInFrame": {"type": "object", "properties": {
        "timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE}},
    "foxglove.FrameTransform": {"type": "object", "properties": {
        "timestamp": _TIME, "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
        "translation": _VEC3, "rotation": _QUAT}},
    "sloshplan.JointState": {"type": "object", "properties": {
        "timestamp": _TIME, "name": {"type": "array", "items": {"type": "string"}},
        "position": _NUMS, "velocity": _NUMS}},
    "sloshplan.SloshHeights": {"type": "object", "properties": {
        "timestamp": _TIME, "t_s": {"type": "number"}, "eta_m": _NUMS, "eta_max_m": {"type": "number"},
        "eta_limit_m": {"type": "number"}, "residual_limit_m": {"type": "number"},
        "limit_now_m": {"type": "number"}, "moving": {"type": "boolean"}}},
    "foxglove.SceneUpdate": {"type": "object", "properties": {
        "deletions": {"type": "array"},
        "entities": {"type": "array", "items": {"type": "object", "properties": {
            "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
            "lifetime": _TIME, "frame_locked": {"type": "boolean"},
            "lines": {"type": "array", "items": {"type": "object", "properties": {
                "type": {"type": "integer"}, "pose": _POSE, "thickness": {"type": "number"},
                "scale_invariant": {"type": "boolean"}, "points": {"type": "array", "items": _VEC3},
                "color": _COLOR}}},
            "cylinders": {"type": "array", "items": {"type": "object", "properties": {
                "pose": _POSE, "size": _VEC3, "bottom_scale": {"type": "number"},
                "top_scale": {"type": "number"}, "color": _COLOR}}}}}}}},
    "foxglove.Log": {"type": "object", "properties": {
        "timestamp": _TIME, "level": {"type": "integer", "minimum": 0, "maximum": 5},
        "message": {"type": "string"}, "name": {"type": "string"}, "file": {"type": "string"},
        "line": {"type": "integer"}}},
}

LOG_INFO, LOG_WARNING, LOG_ERROR = 2, 3, 4
"""foxglove.Log levels."""


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": int(ns // 1_000_000_000), "nsec": int(ns % 1_000_000_000)}


def _yaw_quat(theta: float) -> dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": math.sin(theta / 2.0), "w": math.cos(theta / 2.0)}


def _identity() -> dict[str, Any]:
    return {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": _yaw_quat(0.0)}


def _log_time(start_ns: int, t_s: float) -> int:
    return int(start_ns + round(float(t_s) * 1e9))


def eta_indices(t_s: np.ndarray, rate_hz: float) -> np.ndarray:
    """Verification samples published on `/slosh/eta`: every k-th, k chosen for about rate_hz."""
    t = np.asarray(t_s, dtype=float)
    if t.size < 2:
        return np.arange(t.size)
    step = max(1, int(round(1.0 / (rate_hz * float(np.median(np.diff(t)))))))
    idx = np.arange(0, t.size, step)
    return idx if idx[-1] == t.size - 1 else np.r_[idx, t.size - 1]


def _entity(t0: int, ident: str, **shapes: Any) -> dict[str, Any]:
    ent = {"timestamp": _stamp(t0), "frame_id": "world", "id": ident, "lifetime": {"sec": 0, "nsec": 0},
           "frame_locked": False, "metadata": [], "arrows": [], "cubes": [], "spheres": [], "cylinders": [],
           "lines": [], "triangles": [], "texts": [], "models": []}
    ent.update(shapes)
    return ent


def _p2p_entities(plan: Any, t0: int) -> Iterable[tuple[str, int, dict[str, Any]]]:
    """A point-to-point plan: the optimized path (the spline plan's is /path) and the way-volumes."""
    if getattr(plan, "tray_motion", None) is None:
        return
    pts = plan.tray_motion.state(np.linspace(0.0, plan.t_end_s, PATH_POINTS)).r_m
    yield "/path/optimized", t0, {"deletions": [], "entities": [_entity(t0, "optimized_path", lines=[{
        "type": 0, "pose": _identity(), "thickness": 0.005, "scale_invariant": False,
        "points": [{"x": float(p[0]), "y": float(p[1]), "z": float(p[2])} for p in pts],
        "color": {"r": 1.0, "g": 0.4, "b": 0.1, "a": 1.0}, "colors": [], "indices": []}])]}
    spheres, cubes = [], []
    for centre, size in plan.volumes:
        pose = {"position": {"x": float(centre[0]), "y": float(centre[1]), "z": float(centre[2])},
                "orientation": _yaw_quat(0.0)}
        color = {"r": 0.2, "g": 0.8, "b": 0.3, "a": 0.3}
        if isinstance(size, (int, float)):
            spheres.append({"pose": pose, "size": {"x": 2 * size, "y": 2 * size, "z": 2 * size}, "color": color})
        else:
            cubes.append({"pose": pose, "size": {"x": 2 * size[0], "y": 2 * size[1], "z": 2 * size[2]},
                          "color": color})
    yield "/volumes", t0, {"deletions": [], "entities": [_entity(t0, "volumes", spheres=spheres, cubes=cubes)]}


def _messages(plan: Any, t_s: np.ndarray, js: Any) -> Iterable[tuple[str, int, dict[str, Any]]]:
    """(topic, log_time_ns, message) in time order."""
    t0 = int(plan.start_time_ns)
    # Once, at t = 0: the stage log, the path and the containers.
    for k, stage in enumerate(plan.stages):
        failed = stage.get("status") not in ("ok", "skipped")
        wall = stage.get("wall_s")
        yield "/log", t0 + k, {
            "timestamp": _stamp(t0 + k), "level": LOG_ERROR if failed else LOG_INFO,
            "message": f"stage {stage['name']}: {stage.get('status')}"
                       + (f" in {wall:.3f} s" if isinstance(wall, (int, float)) else ""),
            "name": "sloshplan.pipeline", "file": "", "line": 0}
    s = np.linspace(0.0, 1.0, PATH_POINTS)
    pts = plan.path.position_m(s)
    yield "/path", t0, {"deletions": [], "entities": [{
        "timestamp": _stamp(t0), "frame_id": "world", "id": "path", "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False, "metadata": [], "arrows": [], "cubes": [], "spheres": [], "cylinders": [],
        "lines": [{"type": 0, "pose": _identity(), "thickness": 0.005, "scale_invariant": False,
                   "points": [{"x": float(p[0]), "y": float(p[1]), "z": float(p[2])} for p in pts],
                   "color": {"r": 0.2, "g": 0.5, "b": 1.0, "a": 1.0}, "colors": [], "indices": []}],
        "triangles": [], "texts": [], "models": []}]}
    yield from _p2p_entities(plan, t0)
    radius = plan.container.radius_m if plan.container is not None else 0.03
    height = plan.container.fill_height_m if plan.container is not None else 0.05
    yield "/tray/containers", t0, {"deletions": [], "entities": [{
        "timestamp": _stamp(t0), "frame_id": "tray", "id": "containers", "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": True, "metadata": [], "arrows": [], "cubes": [], "spheres": [], "lines": [],
        "cylinders": [{"pose": {"position": {"x": float(x), "y": float(y), "z": height / 2.0},
                                "orientation": _yaw_quat(0.0)},
                       "size": {"x": 2 * radius, "y": 2 * radius, "z": height},
                       "bottom_scale": 1.0, "top_scale": 1.0,
                       "color": {"r": 0.3, "g": 0.7, "b": 1.0, "a": 0.6}}
                      for x, y in plan.tray.offsets_m],
        "triangles": [], "texts": [], "models": []}]}

    st = plan.motion.state(t_s)
    pose_msgs = []
    for k, t in enumerate(t_s):
        ns = _log_time(t0, t)
        pos = {"x": float(st.r_m[k, 0]), "y": float(st.r_m[k, 1]), "z": float(st.r_m[k, 2])}
        quat = _yaw_quat(float(st.theta_rad[k]))
        pose_msgs.append((ns, [
            ("/tray/pose", {"timestamp": _stamp(ns), "frame_id": "world",
                            "pose": {"position": pos, "orientation": quat}}),
            ("/tf", {"timestamp": _stamp(ns), "parent_frame_id": "world", "child_frame_id": "tray",
                     "translation": pos, "rotation": quat}),
        ] + ([("/joint_states", {"timestamp": _stamp(ns), "name": list(plan.joint_names),
                                 "position": js.q_rad[k].tolist(), "velocity": js.qd_rad_s[k].tolist()})]
             if js is not None else [])))
    v = plan.verification
    eta_msgs = []
    for k in eta_indices(v.t_s, plan.options.rate_hz):
        t = float(v.t_s[k])
        ns = _log_time(t0, t)
        moving = bool(t <= v.t_end_s)
        eta_msgs.append((ns, [("/slosh/eta", {
            "timestamp": _stamp(ns), "t_s": float(t), "eta_m": v.eta_m[k].tolist(),
            "eta_max_m": float(np.max(v.eta_m[k])), "eta_limit_m": float(v.eta_limit_m),
            "residual_limit_m": float(v.residual_limit_m),
            "limit_now_m": float(v.eta_limit_m if moving else v.residual_limit_m), "moving": moving})]))
    merged = sorted(pose_msgs + eta_msgs, key=lambda item: item[0])
    for ns, items in merged:
        for topic, msg in items:
            yield topic, ns, msg
    end_ns = _log_time(t0, float(v.t_s[-1]) if v.t_s.size else plan.t_end_s)
    yield "/log", end_ns, {
        "timestamp": _stamp(end_ns), "level": LOG_INFO if v.passed else LOG_ERROR,
        "message": (f"verification {v.model}: {'passed' if v.passed else 'FAILED'}; peak "
                    f"{v.eta_max_m * 1e3:.3f} mm (limit {v.eta_limit_m * 1e3:.3f}), residual "
                    f"{v.eta_residual_max_m * 1e3:.3f} mm (limit {v.residual_limit_m * 1e3:.3f}); "
                    f"t_end {plan.t_end_s:.4f} s"),
        "name": "sloshplan.verify", "file": "", "line": 0}


def expected_counts(plan: Any, t_s: np.ndarray, with_joints: bool) -> dict[str, int]:
    n = int(np.asarray(t_s).size)
    counts = {"/log": len(plan.stages) + 1, "/path": 1, "/tray/containers": 1, "/tray/pose": n, "/tf": n,
              "/slosh/eta": int(eta_indices(plan.verification.t_s, plan.options.rate_hz).size)}
    if with_joints:
        counts["/joint_states"] = n
    if getattr(plan, "tray_motion", None) is not None:
        counts.update({"/path/optimized": 1, "/volumes": 1})
    return counts


TOPIC_SCHEMAS = {"/log": "foxglove.Log", "/path": "foxglove.SceneUpdate",
                 "/tray/containers": "foxglove.SceneUpdate", "/tray/pose": "foxglove.PoseInFrame",
                 "/tf": "foxglove.FrameTransform", "/joint_states": "sloshplan.JointState",
                 "/slosh/eta": "sloshplan.SloshHeights", "/path/optimized": "foxglove.SceneUpdate",
                 "/volumes": "foxglove.SceneUpdate"}


def read_counts(path: Path) -> dict[str, int]:
    """Messages per topic, reading every record with CRC validation (raises on corruption)."""
    from mcap.reader import make_reader

    counts: Counter[str] = Counter()
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema is None or schema.name != TOPIC_SCHEMAS.get(channel.topic):
                raise SloshplanError(f"run.mcap: topic {channel.topic} has schema "
                                     f"{schema.name if schema else None}")
            json.loads(message.data)
            counts[channel.topic] += 1
    return dict(counts)


def write_mcap(path: Path, plan: Any, t_s: np.ndarray, js: Any) -> dict[str, int]:
    """Write the run log; read it back with CRC checks; return the message count per topic."""
    from mcap.writer import CompressionType, Writer

    with open(path, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD, enable_data_crcs=True)
        writer.start(profile="", library="sloshplan")
        schema_ids = {name: writer.register_schema(name=name, encoding="jsonschema",
                                                   data=json.dumps(schema).encode())
                      for name, schema in SCHEMAS.items()}
        channels: dict[str, int] = {}
        seq: Counter[str] = Counter()
        for topic, ns, msg in _messages(plan, t_s, js):
            if topic not in channels:
                channels[topic] = writer.register_channel(topic=topic, message_encoding="json",
                                                          schema_id=schema_ids[TOPIC_SCHEMAS[topic]])
            writer.add_message(channels[topic], log_time=ns, publish_time=ns,
                               data=json.dumps(msg, allow_nan=False).encode(), sequence=seq[topic])
            seq[topic] += 1
        writer.finish()
    want = expected_counts(plan, t_s, js is not None)
    got = read_counts(path)
    if got != want:
        raise SloshplanError(f"run.mcap read back {got}, expected {want}")
    return got
