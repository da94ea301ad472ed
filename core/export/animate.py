"""Animation: an avatar driven by a motion it was not fitted on, one posed mesh per frame.

Two modes, both generators of :class:`AnimationFrame` (cancellable between frames, on the
avatar's device):

- ``"fast"``: the avatar's :class:`core.avatar.rig.Rig` (canonical mesh conditioned on the
  training mean pose, with the learned skinning field's top-4 weights) skinned forward per
  frame. The same weights go into the glTF export, so a viewer and this mode agree; the
  shape does not change with the pose. Tens of frames per second.
- ``"exact"``: :meth:`core.avatar.avatar.Avatar.posed_mesh` per frame: the pose-conditioned SDF
  evaluated in posed space by correspondence search and meshed, so pose-dependent
  clothing deformation is kept (PINA's animation). Seconds per frame.

Frames: a motion (:class:`core.motion.motion.Motion`) is in the canonical y-up world frame
(metres); its poses drive the avatar's skeleton directly, so the frames' vertices are in
that frame too. An avatar's training poses are in the depth-camera frame, which only
changes the global orientation: :func:`pose_distance` compares the body joints alone.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import numpy as np
import torch
import trimesh

from core.avatar.avatar import Avatar
from core.avatar.drape import drape, draped_surface, garment_drape, hang_arms
from core.avatar.rig import Rig, pose_transforms, rig_avatar, skin, vertex_normals
from core.body.body import linear_blend_skinning
from core.body.skeleton import JOINT_NAMES, axis_angle_to_matrix
from core.files import write_atomic
from core.model.compute import cpu_compute
from core.motion.motion import Motion

MODES = ("fast", "exact")
FORMATS = ("ply", "obj")
FAR_POSE_RAD = 1.2  # a joint this far (radians) from every training pose warns (see Avatar.pose_condition)


@dataclasses.dataclass
class AnimationFrame:
    """One posed mesh of a motion: frame ``index`` (0-based) of ``total``; vertices (V, 3)
    float32 metres in the motion's y-up world frame, faces (F, 3) int64, normals (V, 3)
    float32 unit, ``colors`` (V, 3) uint8 RGB of a textured rig's vertices (else None)."""

    index: int
    total: int
    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    colors: np.ndarray | None = None


def animate(avatar: Avatar, motion: Motion, mode: str = "fast", resolution: int = 128, *, rig: Rig | None = None,
            should_stop: Callable[[], bool] | None = None, colour_rig: Rig | None = None) -> Iterator[AnimationFrame]:
    """Yield the avatar's posed mesh at each frame of ``motion``.

    ``resolution``: cells per axis of the canonical mesh (fast, when no ``rig`` is given)
    or of each posed grid (exact). ``rig``: a rig already built (:func:`core.avatar.rig.rig_avatar`),
    reused by both modes (exact uses it as its guide). Stops before the next frame once
    ``should_stop()`` is true. Warns once when a pose is far from every training pose
    (see :func:`pose_distance`) and still meshes it. Raises ``ValueError`` for an unknown mode.
    ``colour_rig``: a textured rig (:func:`core.export.appearance.textured_rig`) that colours the exact
    mode's meshes (nearest point in the same pose); the fast mode takes colour from ``rig``.
    """
    if mode not in MODES:
        raise ValueError(f"unknown animation mode {mode!r}; use one of {', '.join(MODES)}")
    _warn_if_far(avatar, motion)
    if rig is None:
        rig = rig_avatar(avatar, resolution) if mode == "fast" else avatar.guide_rig()
    frames = (_fast_frames(avatar, motion, rig) if mode == "fast"
              else _exact_frames(avatar, motion, resolution, rig, colour_rig))
    while should_stop is None or not should_stop():
        frame = next(frames, None)
        if frame is None:
            return
        yield frame


def _fast_frames(avatar: Avatar, motion: Motion, rig: Rig) -> Iterator[AnimationFrame]:
    """The rig skinned by each frame's transforms and draped (:func:`core.avatar.drape.drape`),
    with normals from the posed faces."""
    transforms = pose_transforms(avatar, motion.poses, motion.trans)
    faces = torch.as_tensor(rig.faces, device=transforms.device)
    colors = rig_colors(rig)
    garment = garment_drape(avatar, rig.vertices)
    for index in range(motion.num_frames):
        with torch.no_grad(), cpu_compute(avatar.device, avatar.config.threads):
            frame = transforms[index : index + 1]
            vertices = drape(garment, skin(rig, frame), frame)
            normals = vertex_normals(vertices, faces)
        yield AnimationFrame(index, motion.num_frames, vertices[0].cpu().numpy().astype(np.float32), rig.faces,
                             normals[0].cpu().numpy().astype(np.float32), colors)


def rig_colors(rig: Rig) -> np.ndarray | None:
    """(V, 3) uint8 the texture at each vertex of a textured rig (bilinear), None for a grey one."""
    if rig.texture is None or rig.uv is None:
        return None
    from scipy import ndimage

    size = rig.texture.shape[0]
    rows, columns = (1.0 - rig.uv[:, 1]) * size - 0.5, rig.uv[:, 0] * size - 0.5
    return np.stack([ndimage.map_coordinates(rig.texture[..., c], [rows, columns], order=1, mode="nearest")
                     for c in range(3)], axis=1).astype(np.uint8)


def _exact_frames(avatar: Avatar, motion: Motion, resolution: int, rig: Rig,
                  colour_rig: Rig | None = None) -> Iterator[AnimationFrame]:
    """Each frame's posed SDF meshed by :meth:`Avatar.posed_mesh`, then moved as the rig's vertices
    move under the full learned weights when their arm share is hung from the hips and they are
    draped (:mod:`core.avatar.drape`); coloured by ``colour_rig`` if given."""
    from core.export.appearance import posed_colors

    poses = torch.as_tensor(motion.poses, dtype=torch.float32)
    trans = torch.as_tensor(motion.trans, dtype=torch.float32)
    canonical = torch.as_tensor(rig.vertices, device=avatar.device)
    with torch.no_grad(), cpu_compute(avatar.device, avatar.config.threads):
        weights = torch.cat([avatar.model.skinning(chunk) for chunk in canonical.split(65536)])
    garment = garment_drape(avatar, rig.vertices)
    hung = hang_arms(weights, garment.arms)
    for index in range(motion.num_frames):
        mesh = avatar.posed_mesh(poses[index], trans[index], resolution, rig=rig)
        with torch.no_grad():
            transforms = pose_transforms(avatar, poses[index : index + 1], trans[index : index + 1])
            skinned = linear_blend_skinning(canonical[None], weights, transforms)
            draped = drape(garment, linear_blend_skinning(canonical[None], hung, transforms), transforms)
        surface = np.asarray(mesh.vertices, dtype=np.float32)
        colors = None if colour_rig is None else posed_colors(colour_rig, transforms, surface)
        vertices = draped_surface(surface, skinned[0].cpu().numpy(), draped[0].cpu().numpy())
        mesh = trimesh.Trimesh(vertices, mesh.faces, process=False)
        yield AnimationFrame(index, motion.num_frames, vertices, np.asarray(mesh.faces, dtype=np.int64),
                             np.asarray(mesh.vertex_normals, dtype=np.float32), colors)


def pose_distance(avatar: Avatar, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For (N, 24, 3) poses: (N,) radians to the nearest training pose, where the distance
    between two poses is their largest body-joint rotation angle (joint 0, the global
    orientation, is left out: frames differ), and (N,) the joint that sets it there."""
    training, _ = avatar.model.poses()
    trained = axis_angle_to_matrix(training.detach().cpu().double()[:, 1:])  # (T, 23, 3, 3)
    wanted = axis_angle_to_matrix(torch.as_tensor(poses, dtype=torch.float64)[:, 1:])  # (N, 23, 3, 3)
    relative = torch.einsum("tjab,njac->ntjbc", trained, wanted)
    cosine = ((relative.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    angles = torch.arccos(cosine)  # (N, T, 23)
    worst, joint = angles.max(dim=2)  # per training pose
    nearest = worst.argmin(dim=1)
    rows = torch.arange(len(nearest))
    return worst[rows, nearest].numpy(), joint[rows, nearest].numpy() + 1


def _warn_if_far(avatar: Avatar, motion: Motion) -> None:
    """One warning when some frame of ``motion`` is beyond ``FAR_POSE_RAD`` of the training poses."""
    distance, joint = pose_distance(avatar, motion.poses)
    frame = int(np.argmax(distance))
    if distance[frame] > FAR_POSE_RAD:
        warnings.warn(f"motion {motion.name!r} frame {frame} bends the {JOINT_NAMES[joint[frame]]} "
                      f"{np.degrees(distance[frame]):.0f}° away from every pose the avatar was fitted on; "
                      "its clothing there keeps the shape of the nearest fitted poses.", stacklevel=3)


def write_mesh_sequence(frames: Iterable[AnimationFrame], folder: str | Path, fmt: str = "ply",
                        progress: Callable[[AnimationFrame], None] | None = None) -> list[Path]:
    """Write each frame as ``folder/frame_0000.ply`` (or ``.obj``), each file under a
    temporary name renamed when written; returns the paths. ``progress(frame)`` after each."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown mesh format {fmt!r}; use one of {', '.join(FORMATS)}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for frame in frames:
        path = folder / f"frame_{frame.index:04d}.{fmt}"
        mesh = trimesh.Trimesh(frame.vertices, frame.faces, vertex_normals=frame.normals, process=False,
                               vertex_colors=frame.colors)
        write_atomic(path, lambda file: mesh.export(file_obj=file, file_type=fmt))  # noqa: B023 (written here, before the next mesh)
        paths.append(path)
        if progress is not None:
            progress(frame)
    return paths
