"""The avatar as a skinned mesh: what fast animation and the glTF export share.

A :class:`Rig` is the avatar's canonical mesh (canonical frame of :mod:`core.body.skeleton`:
metres, y up, facing +z, body in the Da-pose) with, per vertex, the ``influences`` joints
of largest learned skinning weight and those weights renormalised to sum to one. Skinning
it with the canonical → posed transforms of a pose gives the fast posed mesh; the glTF
export writes the same indices and weights as ``JOINTS_0``/``WEIGHTS_0``, so a viewer's
skinning and ours agree by construction.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from core.avatar.drape import garment_drape, hang_arms
from core.model.compute import cpu_compute

DEFAULT_INFLUENCES = 4  # glTF's JOINTS_0/WEIGHTS_0 carry four joints per vertex


@dataclasses.dataclass
class Rig:
    """Canonical mesh + top-k skinning. vertices/normals (V, 3) float32 canonical metres,
    faces (F, 3) int64, joints (V, k) int64 and weights (V, k) float32 (rows sum to 1),
    ``condition_pose`` (24, 3) the pose whose conditioning shaped this mesh. A textured rig
    (:func:`core.export.appearance.textured_rig`) also has ``uv`` (V, 2) float32 atlas coordinates
    (v up) and ``texture`` (T, T, 3) uint8 (row 0 at v = 1); its vertices are split along the
    atlas seams."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    joints: np.ndarray
    weights: np.ndarray
    condition_pose: np.ndarray
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None

    @property
    def num_vertices(self) -> int:
        return len(self.vertices)


def top_k_weights(weights: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(V, J) skinning weights → joint indices (V, k) and weights (V, k) summing to one: the
    k largest less the (k+1)-th, renormalised, so that the result stays continuous across the
    mesh where the k-th and (k+1)-th joints swap places (plain truncation jumps there by the
    k-th weight, which tore a skirt's loose part by centimetres under motions that barely
    touch it; ``docs/loose-garments.md``). Where that leaves nothing, the plain top k."""
    if k >= weights.shape[-1]:
        values, indices = torch.topk(weights, k, dim=-1)
        return indices, values / values.sum(-1, keepdim=True).clamp_min(1e-12)
    values, indices = torch.topk(weights, k + 1, dim=-1)
    kept = values[..., :k] - values[..., k:]
    total = kept.sum(-1, keepdim=True)
    plain = values[..., :k] / values[..., :k].sum(-1, keepdim=True).clamp_min(1e-12)
    return indices[..., :k], torch.where(total > 1e-6, kept / total.clamp_min(1e-12), plain)


def rig_avatar(avatar, resolution: int = 256, influences: int = DEFAULT_INFLUENCES,
               pose: torch.Tensor | None = None, mesh=None) -> Rig:
    """Extract the canonical mesh (conditioned on ``pose``, the training mean if None) and
    attach the learned skinning field's top-``influences`` weights at its vertices, with a loose
    garment's arm share hung from the hips (:func:`core.avatar.drape.hang_arms`).

    ``mesh`` (a trimesh in canonical space) skips the extraction when the caller has one.
    """
    pose = avatar.mean_pose() if pose is None else pose.to(avatar.device).reshape(24, 3)
    mesh = avatar.canonical_mesh(resolution, pose) if mesh is None else mesh
    vertices = torch.as_tensor(np.asarray(mesh.vertices), dtype=torch.float32, device=avatar.device)
    with torch.no_grad(), cpu_compute(avatar.device, avatar.config.threads):
        weights = torch.cat([avatar.model.skinning(chunk) for chunk in vertices.split(65536)])
    weights = hang_arms(weights, garment_drape(avatar, vertices.cpu().numpy()).arms.to(weights.device))
    joints, weights = top_k_weights(weights, influences)
    return Rig(vertices=vertices.cpu().numpy(), faces=np.asarray(mesh.faces, dtype=np.int64),
               normals=np.asarray(mesh.vertex_normals, dtype=np.float32),
               joints=joints.cpu().numpy(), weights=weights.float().cpu().numpy(),
               condition_pose=pose.detach().cpu().numpy())


def pose_transforms(avatar, poses: torch.Tensor | np.ndarray, trans: torch.Tensor | np.ndarray) -> torch.Tensor:
    """(N, 24, 3) poses and (N, 3) translations (any world frame, metres) → (N, 24, 4, 4)
    canonical → posed transforms of the avatar's skeleton."""
    poses = torch.as_tensor(poses, dtype=torch.float32, device=avatar.device).reshape(-1, 24, 3)
    trans = torch.as_tensor(trans, dtype=torch.float32, device=avatar.device).reshape(-1, 3)
    with torch.no_grad():
        return avatar.model.transforms(poses, trans)


def blended_transforms(rig: Rig, transforms: torch.Tensor) -> torch.Tensor:
    """(N, 24, 4, 4) transforms → (N, V, 3, 4) per-vertex ``Σ_k w_k B_{j_k}`` of the rig's top-k skinning.

    One (V, 24) @ (24, 12) matrix product over the rig's weights scattered into all 24 joints'
    columns, instead of gathering each vertex's k transforms: about five times faster
    (``docs/experiments/defaults.md#blended-transforms``)."""
    transforms = transforms.detach()
    joints = torch.as_tensor(rig.joints, device=transforms.device)
    weights = torch.as_tensor(rig.weights, device=transforms.device, dtype=transforms.dtype)
    dense = torch.zeros(rig.num_vertices, transforms.shape[1], device=transforms.device, dtype=transforms.dtype)
    dense.scatter_(1, joints, weights)
    rows = transforms[:, :, :3, :].reshape(len(transforms), transforms.shape[1], 12)
    return (dense @ rows).reshape(len(transforms), rig.num_vertices, 3, 4)


def skin(rig: Rig, transforms: torch.Tensor) -> torch.Tensor:
    """Linear blend skinning of the rig: (N, 24, 4, 4) transforms → (N, V, 3) posed metres."""
    blended = blended_transforms(rig, transforms)
    vertices = torch.as_tensor(rig.vertices, device=blended.device, dtype=blended.dtype)
    return (blended[..., :3] @ vertices[None, :, :, None])[..., 0] + blended[..., 3]


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(N, V, 3) vertices of meshes sharing (F, 3) faces → (N, V, 3) unit vertex normals
    (area-weighted face normals; outward for outward-facing triangles).

    Vertices are laid out (V, N·3) so that gathering the corners and summing the face normals
    into them are row operations (``index_select``/``index_add_`` along dim 0); along dim 1 of
    (N, V, 3) the same sums took 31 ms instead of 4.5 for a 64,868-face mesh (one thread)."""
    count, num_vertices, _ = vertices.shape
    rows = vertices.permute(1, 0, 2).reshape(num_vertices, count * 3)
    columns = [faces[:, k].contiguous() for k in range(3)]  # each face's k-th corner
    corners = [rows.index_select(0, column).view(-1, count, 3) for column in columns]
    face_normals = torch.linalg.cross(corners[1] - corners[0], corners[2] - corners[0]).reshape(-1, count * 3)
    sums = torch.zeros_like(rows)
    for column in columns:
        sums.index_add_(0, column, face_normals)
    return torch.nn.functional.normalize(sums.view(num_vertices, count, 3).permute(1, 0, 2), dim=-1)
