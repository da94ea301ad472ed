"""BVH import retargeted onto the 24-joint skeleton of :mod:`core.skeleton`.

Any channel order (``Zrotation Xrotation Yrotation`` means R = Rz·Rx·Ry, intrinsic), any
unit (metres, centimetres, millimetres, inches: detected from the skeleton's height, or
given), any up axis and facing direction (detected from the rest skeleton: head above hips,
left hip on the left). Joints are matched by name through :data:`BVH_JOINT_MAP` (names are
compared after dropping a ``prefix:`` such as ``mixamorig:``, case, ``_`` and spaces),
which a caller extends with ``joint_map``.

Retargeting is done in world space relative to each skeleton's rest pose: every mapped
segment takes the BVH segment's world rotation, composed with the fixed rotation that
aligns our T-pose segment with the BVH's rest segment, so BVH skeletons whose rest pose is
not a T-pose (or whose bones are oriented differently) still give the same motion.
Unmapped BVH joints are skipped with a warning (their rotations still move their children);
SMPL joints with no BVH counterpart keep their parent's orientation.
"""

from __future__ import annotations

import dataclasses
import re
import warnings
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from core.motion import Motion, MotionError
from core.skeleton import DEFAULT_TPOSE_JOINTS, JOINT_INDEX, JOINT_NAMES, NUM_JOINTS, PARENTS

# Normalised BVH joint name → SMPL joint name. Mixamo / Unity style by default; CMU's
# LowerBack/Spine/Spine1 layout is recognised by :func:`_spine_aliases`.
BVH_JOINT_MAP: dict[str, str] = {
    "hips": "pelvis", "pelvis": "pelvis", "root": "pelvis",
    "leftupleg": "left_hip", "lefthip": "left_hip", "leftthigh": "left_hip", "lthigh": "left_hip",
    "rightupleg": "right_hip", "righthip": "right_hip", "rightthigh": "right_hip", "rthigh": "right_hip",
    "leftleg": "left_knee", "leftknee": "left_knee", "leftshin": "left_knee", "lshin": "left_knee",
    "leftlowleg": "left_knee",
    "rightleg": "right_knee", "rightknee": "right_knee", "rightshin": "right_knee", "rshin": "right_knee",
    "rightlowleg": "right_knee",
    "leftfoot": "left_ankle", "leftankle": "left_ankle", "lfoot": "left_ankle",
    "rightfoot": "right_ankle", "rightankle": "right_ankle", "rfoot": "right_ankle",
    "lefttoebase": "left_foot", "lefttoe": "left_foot", "lefttoes": "left_foot", "ltoes": "left_foot",
    "righttoebase": "right_foot", "righttoe": "right_foot", "righttoes": "right_foot", "rtoes": "right_foot",
    "spine": "spine1", "spine1": "spine2", "spine2": "spine3", "chest": "spine3", "abdomen": "spine1",
    "neck": "neck", "head": "head",
    "leftshoulder": "left_collar", "leftcollar": "left_collar", "lcollar": "left_collar",
    "leftclavicle": "left_collar",
    "rightshoulder": "right_collar", "rightcollar": "right_collar", "rcollar": "right_collar",
    "rightclavicle": "right_collar",
    "leftarm": "left_shoulder", "leftuparm": "left_shoulder", "leftupperarm": "left_shoulder",
    "lshldr": "left_shoulder",
    "rightarm": "right_shoulder", "rightuparm": "right_shoulder", "rightupperarm": "right_shoulder",
    "rshldr": "right_shoulder",
    "leftforearm": "left_elbow", "leftlowarm": "left_elbow", "leftelbow": "left_elbow", "lforearm": "left_elbow",
    "rightforearm": "right_elbow", "rightlowarm": "right_elbow", "rightelbow": "right_elbow",
    "rforearm": "right_elbow",
    "lefthand": "left_wrist", "leftwrist": "left_wrist", "lhand": "left_wrist",
    "righthand": "right_wrist", "rightwrist": "right_wrist", "rhand": "right_wrist",
    "lefthandmiddle1": "left_hand", "leftfingerbase": "left_hand", "lefthandindex1": "left_hand",
    "righthandmiddle1": "right_hand", "rightfingerbase": "right_hand", "righthandindex1": "right_hand",
}
CORE_JOINTS = ("pelvis", "left_hip", "right_hip", "left_knee", "right_knee",
               "left_shoulder", "right_shoulder", "left_elbow", "right_elbow")
# The child whose direction defines a joint's segment (the chain continues if it is unmapped).
_SEGMENT_CHILD = {
    0: 3, 3: 6, 6: 9, 9: 12, 12: 15, 1: 4, 2: 5, 4: 7, 5: 8, 7: 10, 8: 11,
    13: 16, 14: 17, 16: 18, 17: 19, 18: 20, 19: 21, 20: 22, 21: 23,
}
_UNIT_SCALES = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254}
_EULER_AXES = {"xrotation": "X", "yrotation": "Y", "zrotation": "Z"}
_POSITION_AXES = {"xposition": 0, "yposition": 1, "zposition": 2}


@dataclasses.dataclass
class _BvhJoint:
    name: str
    parent: int
    offset: np.ndarray
    channels: list[str]
    first_channel: int = 0


def load_bvh(path: str | Path, unit: str = "auto", joint_map: dict[str, str] | None = None) -> Motion:
    """A BVH file as a :class:`~core.motion.Motion` on the 24-joint skeleton.

    unit: ``"auto"`` (from the rest skeleton's height) or one of ``m``, ``cm``, ``mm``, ``inch``.
    joint_map: extra BVH joint name → SMPL joint name entries (override the defaults).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as error:
        raise MotionError(f"{path}: cannot read the BVH file ({error})") from error
    joints, frames, frame_time = _parse(text, path)
    mapping = _map_joints(joints, joint_map or {}, path)
    rest = _rest_positions(joints)
    scale = _unit_scale(unit, rest, mapping, path)
    to_canonical = _canonical_axes(rest, mapping, path)
    world_rotations, world_positions = _forward_kinematics(joints, frames)
    poses = _retarget_rotations(world_rotations, rest, mapping, to_canonical)
    trans = world_positions[:, mapping["pelvis"]] @ to_canonical.T * scale
    return Motion(poses, trans, 1.0 / frame_time, path.stem)


def normalise_joint_name(name: str) -> str:
    """``"mixamorig:Left_Up Leg"`` → ``"leftupleg"``: the key used in :data:`BVH_JOINT_MAP`."""
    return re.sub(r"[\s_\-.]", "", name.rsplit(":", 1)[-1]).lower()


def _parse(text: str, path: Path) -> tuple[list[_BvhJoint], np.ndarray, float]:
    """Joints (depth-first order), frame values (N, channels) and frame time (s) of a BVH."""
    marker = re.search(r"^\s*MOTION\s*$", text, flags=re.M)
    if not marker:
        raise MotionError(f"{path}: no MOTION section, not a complete BVH file")
    head, motion = text[: marker.start()], text[marker.end():]
    joints = _parse_hierarchy(head.split(), path)
    channel_count = sum(len(joint.channels) for joint in joints)
    frame_match = re.search(r"Frames:\s*(\d+)", motion)
    time_match = re.search(r"Frame\s+Time:\s*([0-9.eE+-]+)", motion)
    if not frame_match or not time_match or not float(time_match.group(1)) > 0:
        raise MotionError(f"{path}: the MOTION section lacks 'Frames:' or a positive 'Frame Time:'")
    lines = [line for line in motion[time_match.end():].splitlines() if line.strip()]
    try:
        frames = np.array([[float(value) for value in line.split()] for line in lines], dtype=np.float64)
    except ValueError as error:
        raise MotionError(f"{path}: a frame line holds a value that is not a number ({error})") from error
    if len(lines) != int(frame_match.group(1)) or not len(lines) or frames.ndim != 2 or frames.shape[1] != channel_count:
        raise MotionError(
            f"{path}: expected {frame_match.group(1)} frames of {channel_count} values (one per channel), "
            f"found {len(lines)} lines that do not match"
        )
    return joints, frames, float(time_match.group(1))


def _parse_hierarchy(tokens: list[str], path: Path) -> list[_BvhJoint]:
    """The joint tree from the HIERARCHY tokens; End Sites are dropped."""
    if not tokens or tokens[0] != "HIERARCHY" or "ROOT" not in tokens[:2]:
        raise MotionError(f"{path}: the file must start with 'HIERARCHY' then 'ROOT'")
    joints: list[_BvhJoint] = []
    stack: list[int] = []  # open joints; -2 marks an End Site
    channel = 0
    position = 1
    try:
        while position < len(tokens):
            token = tokens[position]
            if token in ("ROOT", "JOINT"):
                if (token == "ROOT") != (not stack) or (stack and stack[-1] == -2):
                    raise MotionError(f"{path}: misplaced {token} {tokens[position + 1]!r} in the hierarchy")
                parent = stack[-1] if stack else -1
                joints.append(_BvhJoint(tokens[position + 1], parent, np.zeros(3), []))
                if tokens[position + 2] != "{":
                    raise MotionError(f"{path}: missing '{{' after joint {tokens[position + 1]!r}")
                stack.append(len(joints) - 1)
                position += 3
            elif token == "End":
                if not stack or tokens[position + 2] != "{":
                    raise MotionError(f"{path}: misplaced End Site in the hierarchy")
                stack.append(-2)
                position += 3
            elif token == "OFFSET":
                values = [float(v) for v in tokens[position + 1 : position + 4]]
                if stack and stack[-1] >= 0:
                    joints[stack[-1]].offset = np.array(values)
                position += 4
            elif token == "CHANNELS":
                count = int(tokens[position + 1])
                names = [name.lower() for name in tokens[position + 2 : position + 2 + count]]
                if not stack or stack[-1] < 0 or any(n not in _EULER_AXES and n not in _POSITION_AXES for n in names):
                    raise MotionError(f"{path}: bad CHANNELS line {' '.join(tokens[position:position + 2 + count])!r}")
                joints[stack[-1]].channels = names
                joints[stack[-1]].first_channel = channel
                channel += count
                position += 2 + count
            elif token == "}":
                if not stack:
                    raise MotionError(f"{path}: unbalanced '}}' in the hierarchy")
                stack.pop()
                position += 1
            else:
                raise MotionError(f"{path}: unexpected {token!r} in the hierarchy")
    except (IndexError, ValueError) as error:
        raise MotionError(f"{path}: truncated or malformed hierarchy ({error})") from error
    if stack or not joints:
        raise MotionError(f"{path}: unbalanced braces in the hierarchy ({len(stack)} left open)")
    return joints


def _map_joints(joints: list[_BvhJoint], extra: dict[str, str], path: Path) -> dict[str, int]:
    """SMPL joint name → BVH joint index, warning about skipped BVH joints."""
    table = dict(BVH_JOINT_MAP)
    names = {normalise_joint_name(joint.name) for joint in joints}
    table.update(_spine_aliases(names))
    table.update({normalise_joint_name(key): value for key, value in extra.items()})
    unknown_targets = {value for value in table.values() if value not in JOINT_INDEX}
    if unknown_targets:
        raise MotionError(f"{path}: joint_map targets {sorted(unknown_targets)} are not SMPL joint names")
    mapping: dict[str, int] = {}
    skipped = []
    for index, joint in enumerate(joints):
        target = table.get(normalise_joint_name(joint.name))
        if target is None or target in mapping:
            skipped.append(joint.name)
        else:
            mapping[target] = index
    if not mapping:
        raise MotionError(f"{path}: no BVH joint name matches the 24-joint skeleton; pass a joint_map")
    missing = [name for name in CORE_JOINTS if name not in mapping]
    if missing:
        raise MotionError(f"{path}: joints {missing} have no BVH counterpart; pass a joint_map naming them")
    if skipped:
        warnings.warn(f"{path}: BVH joints skipped (no 24-joint counterpart): {', '.join(skipped)}", stacklevel=3)
    return mapping


def _spine_aliases(names: set[str]) -> dict[str, str]:
    """CMU's layout (LowerBack, Spine, Spine1) shifts the spine names up by one."""
    if "lowerback" in names:
        return {"lowerback": "spine1", "spine": "spine2", "spine1": "spine3"}
    return {}


def _rest_positions(joints: list[_BvhJoint]) -> np.ndarray:
    """(J, 3) rest (all channels zero) joint positions, BVH axes and units."""
    positions = np.zeros((len(joints), 3))
    for index, joint in enumerate(joints):
        positions[index] = joint.offset + (positions[joint.parent] if joint.parent >= 0 else 0.0)
    return positions


def _unit_scale(unit: str, rest: np.ndarray, mapping: dict[str, int], path: Path) -> float:
    """Metres per BVH unit, given or detected from the hip-to-head (or shoulder) height."""
    if unit != "auto":
        if unit not in _UNIT_SCALES:
            raise MotionError(f"{path}: unknown unit {unit!r}; use one of {sorted(_UNIT_SCALES)} or 'auto'")
        return _UNIT_SCALES[unit]
    feet = [mapping[name] for name in ("left_ankle", "right_ankle", "left_knee", "right_knee") if name in mapping]
    tops = [mapping[name] for name in ("head", "neck", "left_shoulder", "right_shoulder") if name in mapping]
    span = float(np.linalg.norm(rest[tops].mean(0) - rest[feet].mean(0)))
    # Knee/ankle to head/shoulder spans 0.9–1.6 m for people from children to tall adults.
    for name, low, high in (("m", 0.3, 3.0), ("inch", 15.0, 80.0), ("cm", 80.0, 300.0), ("mm", 300.0, 3000.0)):
        if low <= span < high:
            return _UNIT_SCALES[name]
    raise MotionError(f"{path}: cannot tell the unit from a skeleton span of {span:g}; pass unit='m', 'cm', ...")


def _canonical_axes(rest: np.ndarray, mapping: dict[str, int], path: Path) -> np.ndarray:
    """(3, 3) rotation from BVH axes to canonical ones (left → +x, up → +y, forward → +z)."""
    top = [mapping[name] for name in ("head", "neck", "spine3", "spine2", "left_shoulder") if name in mapping]
    up = _dominant_axis(rest[top[0]] - rest[mapping["pelvis"]])
    left = _dominant_axis(rest[mapping["left_hip"]] - rest[mapping["right_hip"]])
    if abs(float(up @ left)) > 0.5:
        raise MotionError(f"{path}: cannot tell up from left in the rest skeleton (hips stacked vertically?)")
    return np.stack([left, up, np.cross(left, up)])


def _dominant_axis(vector: np.ndarray) -> np.ndarray:
    """The signed coordinate axis closest to ``vector``."""
    axis = np.zeros(3)
    index = int(np.argmax(np.abs(vector)))
    axis[index] = np.sign(vector[index]) or 1.0
    return axis


def _forward_kinematics(joints: list[_BvhJoint], frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World rotations (N, J, 3, 3) and positions (N, J, 3) of every BVH joint per frame."""
    count = len(frames)
    rotations = np.zeros((count, len(joints), 3, 3))
    positions = np.zeros((count, len(joints), 3))
    for index, joint in enumerate(joints):
        local_rotation, local_translation = _local_transform(joint, frames)
        if joint.parent < 0:
            rotations[:, index] = local_rotation
            positions[:, index] = local_translation
        else:
            parent_rotation = rotations[:, joint.parent]
            rotations[:, index] = parent_rotation @ local_rotation
            positions[:, index] = positions[:, joint.parent] + (parent_rotation @ local_translation[..., None])[..., 0]
    return rotations, positions


def _local_transform(joint: _BvhJoint, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A joint's local rotations (N, 3, 3) and translations (N, 3) from its channels.

    Rotation channels compose in their listed order (intrinsic); position channels, when
    present, replace the offset.
    """
    values = frames[:, joint.first_channel : joint.first_channel + len(joint.channels)]
    order = "".join(_EULER_AXES[name] for name in joint.channels if name in _EULER_AXES)
    angles = values[:, [i for i, name in enumerate(joint.channels) if name in _EULER_AXES]]
    rotation = Rotation.from_euler(order, angles, degrees=True).as_matrix() if order else np.tile(np.eye(3), (len(frames), 1, 1))
    translation = np.tile(joint.offset, (len(frames), 1))
    for i, name in enumerate(joint.channels):
        if name in _POSITION_AXES:
            translation[:, _POSITION_AXES[name]] = values[:, i]
    return rotation, translation


def _retarget_rotations(
    world_rotations: np.ndarray, rest: np.ndarray, mapping: dict[str, int], to_canonical: np.ndarray
) -> np.ndarray:
    """(N, 24, 3) local axis-angle poses from BVH world rotations, via rest-pose alignment."""
    ours = np.asarray(DEFAULT_TPOSE_JOINTS)
    rest_canonical = rest @ to_canonical.T
    count = world_rotations.shape[0]
    world = np.zeros((count, NUM_JOINTS, 3, 3))
    alignment = np.zeros((NUM_JOINTS, 3, 3))
    for joint, name in enumerate(JOINT_NAMES):
        parent = PARENTS[joint]
        alignment[joint] = _rest_alignment(joint, ours, rest_canonical, mapping, alignment[parent] if parent >= 0 else np.eye(3))
        if name in mapping:
            bvh_world = to_canonical @ world_rotations[:, mapping[name]] @ to_canonical.T
            world[:, joint] = bvh_world @ alignment[joint]
        else:
            world[:, joint] = world[:, parent]
            alignment[joint] = alignment[parent]
    local = world.copy()
    local[:, 1:] = np.swapaxes(world[:, list(PARENTS[1:])], -1, -2) @ world[:, 1:]
    return Rotation.from_matrix(local.reshape(-1, 3, 3)).as_rotvec().reshape(count, NUM_JOINTS, 3)


def _rest_alignment(
    joint: int, ours: np.ndarray, theirs: np.ndarray, mapping: dict[str, int], parent_alignment: np.ndarray
) -> np.ndarray:
    """Rotation taking our T-pose segment of ``joint`` onto the BVH's rest segment (canonical axes).

    Joints without a mapped descendant along their chain reuse their parent's alignment.
    """
    name = JOINT_NAMES[joint]
    child = _SEGMENT_CHILD.get(joint)
    while child is not None and JOINT_NAMES[child] not in mapping:
        child = _SEGMENT_CHILD.get(child)
    if name not in mapping or child is None:
        return parent_alignment
    source = ours[child] - ours[joint]
    target = theirs[mapping[JOINT_NAMES[child]]] - theirs[mapping[name]]
    if np.linalg.norm(target) < 1e-9:
        return parent_alignment
    rotation, _ = Rotation.align_vectors(target[None], source[None])
    return rotation.as_matrix()
