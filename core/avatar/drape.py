"""Gravity drape of a loose garment over a lifted thigh, in posed space, for both animation modes.

Skinning moves a skirt's hem with a blend of the pelvis and the thighs (:mod:`core.model.loose`),
so under a squat or when sitting the hem rides up to knee height, where cloth would lie on the
thigh and hang down from the knee. No skinning weights do that: the fold is at the knee, and
what hangs from it does not turn with any bone. :func:`drape` lays it as inextensible cloth
would (``docs/loose-garments.md``): for a thigh lifted beyond ``DRAPE_FROM_RAD`` from its rest
direction in the pelvis frame, the garment points on the side it lifts towards follow that thigh
rigidly (they rest on it), and what then reaches past the knee along the thigh hangs down from
the knee's plane under gravity (−y of the posed frame: the motions' y-up world), keeping its
length. A thigh that hangs changes nothing. Which points are garment (:func:`garment_drape`)
comes from the canonical geometry alone: beyond ``LOOSE_FROM_M`` of the body, nearest its lower
part, fully from ``GARMENT_FULL_M``; each thigh's share by the point's side of the body's midline.
The same points' arm weights go to their lower body (:func:`hang_arms`): a skirt's side level
with the hand hangs from the hips.

Fast mode and the tear measure drape the skinned rig's vertices; exact mode moves each vertex of
its posed surface by the drape of the nearest posed rig vertex (:func:`draped_surface`); a baked
glTF clip carries it in its morph targets (:func:`canonical_offsets`).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.spatial
import torch

from core.body.skeleton import JOINT_INDEX as J
from core.model.loose import LOOSE_FROM_M, LOWER_BODY

DRAPE_FROM_RAD = 0.5  # a thigh lifted less than this from its rest direction leaves the garment as skinned
DRAPE_FULL_RAD = 1.2  # fully draped from this lift on
GARMENT_FULL_M = 0.25  # canonical distance from the body from which a lower-body point drapes fully
FRONT_WIDTH_M = 0.25  # the ramp, along the lift's direction, from the thigh's back to its front
SIDE_WIDTH_M = 0.15  # width of the logistic that shares a point between the thighs across the midline
ARMS_FULL_M = 0.10  # canonical distance from the body from which a lower-body point keeps no arm weight
SIDES = ("left", "right")
ARMS = tuple(J[f"{side}_{part}"] for side in SIDES for part in ("shoulder", "elbow", "wrist", "hand"))


@dataclasses.dataclass
class Drape:
    """What :func:`drape` needs of a set of canonical points (V, 3) metres: ``garment`` (V,) 0..1
    how much each drapes, ``arms`` (V,) 0..1 how much of its arm weights :func:`hang_arms` moves,
    ``share`` (V, 2) the left and right thigh's part (rows sum to 1), and the skeleton's
    canonical joints ``joints`` (24, 3)."""

    canonical: torch.Tensor
    garment: torch.Tensor
    arms: torch.Tensor
    share: torch.Tensor
    joints: torch.Tensor


def _smoothstep(x: torch.Tensor) -> torch.Tensor:
    x = x.clamp(0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def canonical_joints(model) -> torch.Tensor:
    """(24, 3) the joints of a :class:`core.model.pina.PinaModel`'s skeleton in its canonical pose."""
    canonical = torch.linalg.inv(model.canonical_inverse)
    return (canonical[:, :3, :3] @ model.bind_joints[:, :, None])[..., 0] + canonical[:, :3, 3]


def garment_drape(avatar, canonical: np.ndarray) -> Drape:
    """The :class:`Drape` of canonical points (V, 3) of ``avatar``: garment where they lie beyond
    ``LOOSE_FROM_M`` of the body nearest its lower part, shared between the thighs by their side
    of the body's midline (a logistic ``SIDE_WIDTH_M`` wide, so a point between the legs sees both)."""
    body = avatar.model.body
    distance, nearest = scipy.spatial.cKDTree(body.vertices.cpu().numpy()).query(canonical, k=1)
    lower = torch.as_tensor(body.weights.cpu().numpy()[nearest][:, list(LOWER_BODY)].sum(1) > 0.5)
    distance = torch.as_tensor(distance)
    joints = canonical_joints(avatar.model).float()
    hips = joints[[J["left_hip"], J["right_hip"]]].cpu().double()
    across = torch.nn.functional.normalize(hips[0] - hips[1], dim=0)
    left = torch.sigmoid((torch.as_tensor(canonical, dtype=torch.float64) - hips.mean(0)) @ across / SIDE_WIDTH_M)

    def ramp(full_m: float) -> torch.Tensor:
        gate = lower * _smoothstep((distance - LOOSE_FROM_M) / (full_m - LOOSE_FROM_M))
        return gate.float().to(avatar.device)

    return Drape(canonical=torch.as_tensor(canonical, dtype=torch.float32, device=avatar.device),
                 garment=ramp(GARMENT_FULL_M), arms=ramp(ARMS_FULL_M),
                 share=torch.stack([left, 1.0 - left], dim=1).float().to(avatar.device), joints=joints)


def hang_arms(weights: torch.Tensor, gate: torch.Tensor) -> torch.Tensor:
    """(V, 24) skinning weights with ``gate`` (V,) of the arms' share moved to the point's lower-body
    joints, in their proportions (the pelvis where it has none): a skirt's side level with the hand
    hangs from the hips, not a little from the wrist (``docs/loose-garments.md``)."""
    arms, lower = list(ARMS), list(LOWER_BODY)
    moved = weights[:, arms] * gate[:, None]
    out = weights.clone()
    out[:, arms] -= moved
    legs = out[:, lower]
    pelvis = torch.zeros_like(legs)
    pelvis[:, lower.index(J["pelvis"])] = 1.0
    total = legs.sum(1, keepdim=True)
    share = torch.where(total > 1e-6, legs / total.clamp_min(1e-6), pelvis)
    out[:, lower] += moved.sum(1, keepdim=True) * share
    return out


def drape(d: Drape, posed: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """(N, V, 3) skinned positions of ``d``'s points under (N, 24, 4, 4) canonical → posed transforms
    → the same draped (module doc); unchanged where no thigh is lifted beyond ``DRAPE_FROM_RAD``."""
    down = torch.tensor([0.0, -1.0, 0.0], dtype=posed.dtype, device=posed.device)
    joints = (transforms[:, :, :3, :3] @ d.joints[None, :, :, None])[..., 0] + transforms[:, :, :3, 3]
    pelvis = transforms[:, J["pelvis"], :3, :3]
    out = posed
    for column, side in enumerate(SIDES):
        hip, knee = J[f"{side}_hip"], J[f"{side}_knee"]
        rest = torch.nn.functional.normalize(d.joints[knee] - d.joints[hip], dim=0)
        thigh = torch.nn.functional.normalize(joints[:, knee] - joints[:, hip], dim=-1)  # (N, 3) posed
        local = (pelvis.transpose(1, 2) @ thigh[:, :, None])[..., 0]  # the thigh in the pelvis frame
        lift = torch.arccos((local @ rest).clamp(-1.0, 1.0))
        active = _smoothstep((lift - DRAPE_FROM_RAD) / (DRAPE_FULL_RAD - DRAPE_FROM_RAD))
        if not bool((active > 0).any()):
            continue
        toward = torch.nn.functional.normalize(local - (local @ rest)[:, None] * rest, dim=-1)  # (N, 3)
        front = _smoothstep(((d.canonical - d.joints[hip]) @ toward.T).T / FRONT_WIDTH_M + 0.3)  # (N, V)
        amount = active[:, None] * d.garment[None] * d.share[None, :, column] * front
        out = out + amount[..., None] * (_rigid(d.canonical, transforms[:, hip]) - out)
        past = ((out - joints[:, None, knee]) * thigh[:, None]).sum(-1).clamp_min(0.0)
        out = out + (amount * past)[..., None] * (down - thigh)[:, None]
    return out


def _rigid(canonical: torch.Tensor, transform: torch.Tensor) -> torch.Tensor:
    """(N, V, 3) canonical points (V, 3) moved by (N, 4, 4) rigid transforms."""
    return canonical[None] @ transform[:, :3, :3].transpose(1, 2) + transform[:, None, :3, 3]


def draped_surface(vertices: np.ndarray, skinned: np.ndarray, draped: np.ndarray) -> np.ndarray:
    """(M, 3) vertices of a posed surface moved by the drape (``draped − skinned``, (V, 3)) of the
    nearest skinned guide point: exact mode's surface has no canonical points of its own."""
    nearest = scipy.spatial.cKDTree(skinned).query(vertices, k=1)[1]
    return (vertices + (draped - skinned)[nearest]).astype(np.float32)


def canonical_offsets(blended: torch.Tensor, skinned: torch.Tensor, draped: torch.Tensor) -> torch.Tensor:
    """(V, 3) canonical displacements that skinning by the per-vertex (V, 3, 4) ``blended`` transforms
    turns into the posed drape ``draped − skinned`` (V, 3): a morph target before skinning."""
    return torch.linalg.solve(blended[:, :, :3], (draped - skinned)[:, :, None])[..., 0]
