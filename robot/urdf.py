"""URDFs as the ecosystem ships them: the serial chain from a base frame to a named tip frame.

A real URDF is a tree (tool0, flange, a `base` frame, a gripper's fingers). `extract_chain`
keeps the links from ``base_frame`` (default: the root) down to ``tip_frame`` and the joints
between them, drops every other branch, turns joints listed in ``locked`` into fixed joints at
the given value, and writes the chain as a small URDF for pinocchio. Continuous joints become
revolute joints (one angle, rad) and are reported as unbounded; a mimic joint on the chain is
refused unless it is locked. Links are the frames: ``tip_frame`` and ``base_frame`` name links.

Packaged robot descriptions: ``example-robot-data:<name>`` (a name of ``EXAMPLE_ROBOT_DATA``
or a path below the package's ``robots/`` folder) resolves to the installed file.
"""

from __future__ import annotations

import logging
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from sloshplan.errors import InputFileError, SceneError
from sloshplan.inputs import URDF_FILE_MAX_BYTES, read_input
from sloshplan.robot.dh import rotation_to_rpy, rpy_to_rotation

logger = logging.getLogger(__name__)

#: Prefix of a scene's ``robot.model`` that names a URDF of the example-robot-data package.
ERD_PREFIX = "example-robot-data:"
#: example-robot-data robots by short name -> path below its share/example-robot-data/robots/.
EXAMPLE_ROBOT_DATA = {
    "ur3": "ur_description/urdf/ur3_robot.urdf",
    "ur5": "ur_description/urdf/ur5_robot.urdf",
    "ur10": "ur_description/urdf/ur10_robot.urdf",
    "panda": "panda_description/urdf/panda.urdf",
    "kinova": "kinova_description/robots/kinova.urdf",
}
#: Joint types a chain may hold (continuous -> revolute without position limits).
CHAIN_JOINT_TYPES = ("revolute", "continuous", "prismatic", "fixed")
#: How many names an error message lists before "...".
MAX_LISTED = 40
#: A joint origin farther than this from its parent link (m) is a scale error, as a path point
#: beyond the scene's workspace bound (100 m): 1e300 m ran the IK's SVD into NaN (an internal error).
ORIGIN_BOUND_M = 100.0
#: An origin's roll, pitch or yaw beyond this (rad) is not an angle a description means.
ANGLE_BOUND_RAD = 100.0
#: A joint axis shorter than this (or longer than its inverse) is not a direction: pinocchio
#: normalizes the axis, and from "0 0 0" it built a joint that scales instead of rotating.
AXIS_NORM_RANGE = (1.0e-6, 1.0e6)
#: The <limit> attributes read as numbers (pinocchio refused a NaN or inf with "not a valid URDF").
LIMIT_ATTRIBUTES = ("lower", "upper", "velocity", "effort")
#: Of those, the magnitudes (>= 0; velocity 0 reads as "not given", see robot.model).
NONNEGATIVE_LIMITS = ("velocity", "effort")


@dataclass(frozen=True)
class Chain:
    """The extracted chain: its URDF text and what was done to the original tree."""

    xml: str
    root_frame: str  # the URDF's root link
    base_frame: str
    tip_frame: str
    joint_names: tuple[str, ...]  # movable joints, base to tip
    unbounded: tuple[str, ...]  # continuous joints (no position limits)
    locked: Mapping[str, float]
    dropped: tuple[str, ...]  # joints off the chain


def _listing(names) -> str:
    names = list(names)
    more = f", ... ({len(names)} in all)" if len(names) > MAX_LISTED else ""
    return ", ".join(names[:MAX_LISTED]) + more


def resolve_model_path(model: str) -> Path:
    """The URDF file of ``example-robot-data:<name or relative path>`` (InputFileError if absent)."""
    import importlib.metadata as md

    key = "robot.model"
    name = model[len(ERD_PREFIX):]
    rel = EXAMPLE_ROBOT_DATA.get(name, name)
    if rel not in EXAMPLE_ROBOT_DATA.values() and not rel.endswith(".urdf"):
        raise SceneError(f"{key}: unknown robot {model!r} (valid: "
                         f"{', '.join(ERD_PREFIX + k for k in EXAMPLE_ROBOT_DATA)}, or "
                         f"{ERD_PREFIX}<path below robots/>.urdf)", key=key)
    try:
        dist = md.distribution("example-robot-data")
    except md.PackageNotFoundError:
        raise SceneError(f"{key}: {model} needs the example-robot-data package, which is not installed "
                         "(pip install example-robot-data, or pip install 'sloshplan[test]')", key=key) from None
    path = Path(str(dist.locate_file(f"cmeel.prefix/share/example-robot-data/robots/{rel}")))
    if not path.is_file():
        raise InputFileError(f"{key}: {model}: {path} not found in example-robot-data {dist.version}", key=key,
                             file=str(path))
    return path


def _parse(path: Path) -> ET.Element:
    data = read_input(path, max_bytes=URDF_FILE_MAX_BYTES, what="URDF file", key="robot.model")
    try:
        root = ET.fromstring(data)
    except ET.ParseError as exc:
        raise InputFileError(f"{path}: not valid XML ({exc})", file=str(path)) from None
    if root.tag != "robot":
        raise InputFileError(f"{path}: not a URDF (root element <{root.tag}>, expected <robot>)", file=str(path))
    return root


def _floats(text: str | None, default: tuple[float, ...]) -> np.ndarray:
    return np.array([float(v) for v in text.split()] if text else default, dtype=float)


def _vector(path: Path, joint: ET.Element, tag: str, attr: str, default: tuple[float, ...]) -> np.ndarray:
    """The joint's <tag attr="x y z"> as three finite numbers (`default` when absent); InputFileError
    naming the joint otherwise."""
    element = joint.find(tag)
    text = None if element is None else element.get(attr)
    try:
        v = _floats(text, default)
    except ValueError:
        v = np.full(0, np.nan)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise InputFileError(f"{path}: joint {joint.get('name')!r}: <{tag} {attr}={text!r}> is not three finite "
                             "numbers", file=str(path))
    return v


def _check_joint(path: Path, joint: ET.Element) -> None:
    """A chain joint's origin, axis and limits: numbers in the ranges a robot description can mean."""
    where = f"{path}: joint {joint.get('name')!r}"
    xyz = _vector(path, joint, "origin", "xyz", (0.0, 0.0, 0.0))
    if math.hypot(*xyz) > ORIGIN_BOUND_M:
        raise InputFileError(f"{where}: origin {math.hypot(*xyz):.3g} m from its parent link, beyond "
                             f"{ORIGIN_BOUND_M:g} m (a length in mm typed as m?)", file=str(path))
    rpy = _vector(path, joint, "origin", "rpy", (0.0, 0.0, 0.0))
    if np.max(np.abs(rpy)) > ANGLE_BOUND_RAD:
        raise InputFileError(f"{where}: origin rpy beyond {ANGLE_BOUND_RAD:g} rad (an angle in degrees?)",
                             file=str(path))
    if joint.get("type") == "fixed":
        return
    norm = math.hypot(*_vector(path, joint, "axis", "xyz", (1.0, 0.0, 0.0)))
    if not AXIS_NORM_RANGE[0] <= norm <= AXIS_NORM_RANGE[1]:
        raise InputFileError(f"{where}: axis of length {norm:.3g} is not a direction", file=str(path))
    limit = joint.find("limit")
    for attr in LIMIT_ATTRIBUTES:
        text = None if limit is None else limit.get(attr)
        try:
            ok = text is None or math.isfinite(float(text))
        except ValueError:
            ok = False
        if not ok:
            raise InputFileError(f"{where}: <limit {attr}={text!r}> is not a finite number", file=str(path))
        if text is not None and attr in NONNEGATIVE_LIMITS and float(text) < 0:
            raise InputFileError(f"{where}: <limit {attr}={text!r}> is negative", file=str(path))


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


def _fmt(v: float) -> str:
    return repr(float(v))


def urdf_rpy(R: np.ndarray) -> tuple[float, float, float]:
    """URDF roll, pitch, yaw of R, also at pitch = +-pi/2 (where roll and yaw share one axis)."""
    if math.hypot(R[0, 0], R[1, 0]) > 1e-9:
        return rotation_to_rpy(R)
    if R[2, 0] < 0:  # pitch = +pi/2, yaw = 0: R = Ry(pi/2) Rx(roll)
        return math.atan2(R[0, 1], R[1, 1]), math.pi / 2, 0.0
    return math.atan2(-R[0, 1], R[1, 1]), -math.pi / 2, 0.0


def _locked_origin(joint: ET.Element, value: float) -> tuple[str, str]:
    """(xyz, rpy) of the fixed joint that replaces ``joint`` held at ``value`` (rad or m)."""
    origin = joint.find("origin")
    xyz = _floats(None if origin is None else origin.get("xyz"), (0.0, 0.0, 0.0))
    rpy = _floats(None if origin is None else origin.get("rpy"), (0.0, 0.0, 0.0))
    axis_el = joint.find("axis")
    axis = _floats(None if axis_el is None else axis_el.get("xyz"), (1.0, 0.0, 0.0))  # checked: _check_joint
    R = rpy_to_rotation(tuple(rpy))
    if joint.get("type") == "prismatic":
        xyz = xyz + R @ (axis / np.linalg.norm(axis)) * value
    else:
        R = R @ _axis_rotation(axis, value)
    return " ".join(map(_fmt, xyz)), " ".join(map(_fmt, urdf_rpy(R)))


def _tree(path: Path, root: ET.Element) -> tuple[list[str], dict[str, ET.Element], str]:
    """(link names, child link -> joint element, root link)."""
    links = [ln.get("name") for ln in root.findall("link")]
    by_child: dict[str, ET.Element] = {}
    for j in root.findall("joint"):
        parent, child = j.find("parent"), j.find("child")
        if parent is None or child is None:
            raise InputFileError(f"{path}: joint {j.get('name')!r} lacks <parent> or <child>", file=str(path))
        by_child[child.get("link")] = j
    roots = [ln for ln in links if ln not in by_child]
    if len(roots) != 1:
        raise InputFileError(f"{path}: not a URDF tree ({len(roots)} root links: {_listing(roots)})",
                             file=str(path))
    return links, by_child, roots[0]


def _pick_tip(path: Path, root: ET.Element, links: list[str], tip_frame: str | None) -> str:
    key = "robot.tip_frame"
    if tip_frame is not None:
        if tip_frame not in links:
            raise SceneError(f"{key}: {tip_frame!r} is not a link of {path.name} (valid: {_listing(links)})",
                             key=key)
        return tip_frame
    parents = {j.find("parent").get("link") for j in root.findall("joint")}
    leaves = [ln for ln in links if ln not in parents]
    if len(leaves) != 1:
        raise SceneError(f"{key}: required, {path.name} has {len(leaves)} leaf links; name the frame that "
                         f"carries the tray (candidates: {_listing(leaves)}; any link works)", key=key)
    return leaves[0]


def extract_chain(path: Path, *, tip_frame: str | None = None, base_frame: str | None = None,
                  locked: Mapping[str, float] | None = None) -> Chain:
    """The serial chain base_frame -> tip_frame of the URDF at ``path`` (see the module doc)."""
    root = _parse(path)
    links, by_child, root_link = _tree(path, root)
    tip = _pick_tip(path, root, links, tip_frame)
    up = [tip]  # tip, its parent, ..., the root
    while up[-1] in by_child:
        up.append(by_child[up[-1]].find("parent").get("link"))
        if len(up) > len(links):
            raise InputFileError(f"{path}: the joints form a loop above {tip!r}", file=str(path))
    base = base_frame if base_frame is not None else root_link
    if base not in up:
        key = "robot.base_frame"
        raise SceneError(f"{key}: {base!r} is not above tip_frame {tip!r} in {path.name} "
                         f"(valid: {_listing(reversed(up))})", key=key)
    chain_links = list(reversed(up[: up.index(base) + 1]))
    joints = [by_child[ln] for ln in chain_links[1:]]
    movable = [j.get("name") for j in joints if j.get("type") != "fixed"]
    locked = dict(locked or {})
    for name in locked:
        if name not in movable:
            key = f"robot.locked_joints_rad.{name}"
            raise SceneError(f"{key}: no movable joint {name!r} between {base!r} and {tip!r} "
                             f"(valid: {_listing(movable)})", key=key)
    out = ET.Element("robot", name=root.get("name") or path.stem)
    for ln in chain_links:
        ET.SubElement(out, "link", name=ln)
    names, unbounded = [], []
    for j in joints:
        name, kind = j.get("name"), j.get("type")
        if kind not in CHAIN_JOINT_TYPES:
            raise InputFileError(f"{path}: joint {name!r} on the chain is {kind}; supported: "
                                 f"{', '.join(CHAIN_JOINT_TYPES)}", file=str(path))
        _check_joint(path, j)
        if j.find("mimic") is not None and name not in locked:
            key = "robot.locked_joints_rad"
            raise SceneError(f"{key}: joint {name!r} on the chain mimics {j.find('mimic').get('joint')!r}; "
                             f"mimic joints are not planned, lock it ({key}: {{{name}: value}})", key=key)
        new = ET.SubElement(out, "joint", name=name, type=kind)
        ET.SubElement(new, "parent", link=j.find("parent").get("link"))
        ET.SubElement(new, "child", link=j.find("child").get("link"))
        if name in locked:
            xyz, rpy = _locked_origin(j, float(locked[name]))
            new.set("type", "fixed")
            ET.SubElement(new, "origin", xyz=xyz, rpy=rpy)
            continue
        if j.find("origin") is not None:
            new.append(j.find("origin"))
        if kind == "fixed":
            continue
        if j.find("axis") is not None:
            new.append(j.find("axis"))
        lim = j.find("limit")
        attrs = dict(lim.attrib) if lim is not None else {}
        if kind == "continuous":
            new.set("type", "revolute")
            attrs.update(lower=_fmt(-math.pi), upper=_fmt(math.pi))
            unbounded.append(name)
        attrs.setdefault("effort", "0")
        attrs.setdefault("velocity", "0")
        ET.SubElement(new, "limit", attrs)
        names.append(name)
    if not names:
        raise SceneError(f"robot.tip_frame: no movable joint between {base!r} and {tip!r} in {path.name}",
                         key="robot.tip_frame")
    kept = {j.get("name") for j in joints}
    dropped = tuple(j.get("name") for j in root.findall("joint") if j.get("name") not in kept)
    logger.debug("chain %s -> %s: %d joints, dropped %d, locked %s", base, tip, len(names), len(dropped), locked)
    return Chain(xml=ET.tostring(out, encoding="unicode"), root_frame=root_link, base_frame=base, tip_frame=tip,
                 joint_names=tuple(names), unbounded=tuple(unbounded), locked=locked, dropped=dropped)
