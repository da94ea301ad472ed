"""Pose refinement against a fitted avatar: the training frames tracked again on its own surface.

The pose tracker (:mod:`core.pose_fit`) fits the body model with a clothing thickness per body
part. Loose clothing is no offset of the body, and one view cannot tell a thicker garment from
a body farther away, so its poses carry offsets per body part (trousers: pelvis and hips ~7 mm
too far along the camera rays, knees ~5 mm too near) that the fit's pose corrections barely
undo: they follow the gradient of the on-surface SDF, which a shape fused from those very poses
already explains. A first fit learns the clothed surface; the same Gauss–Newton tracker with that
surface as its body (the canonical mesh unposed to the bind pose by the learned skinning, no
thickness to trade for distance, the tracker's silhouette and free-space terms intact) refits
each training frame's pose from its optimised one, and a second fit starts from those poses.

Frames: observed points in the depth-camera frame, canonical points in :mod:`core.skeleton`'s
(metres throughout).
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from core.pose_fit import (FrameState, GaussNewtonTracker, Observation, PoseFitOptions, PoseFitter, SkinnedSurface,
                           area_weighted_vertices)

SURFACE_POINTS = 2000  # avatar surface points the tracker fits (the body model's subset: PoseFitOptions.body_points)
SURFACE_RESOLUTION = 128  # the canonical mesh they are drawn from
ITERATIONS = 8  # Gauss–Newton iterations per frame, from the optimised pose


def refine_options(options: PoseFitOptions | None = None) -> PoseFitOptions:
    """The tracker's options for an avatar's surface: no clothing thickness and the same cost for
    observed points outside the surface as inside (the surface is the clothing's)."""
    options = options or PoseFitOptions()
    return dataclasses.replace(options, thickness_bounds_m=(0.0, 0.0), outside_weight=1.0,
                               outside_scale_m=options.robust_scale_m)


def avatar_surface(avatar, count: int = SURFACE_POINTS, resolution: int = SURFACE_RESOLUTION,
                   seed: int = 0) -> SkinnedSurface:
    """``count`` points of ``avatar``'s canonical surface (mean-pose conditioning, meshed at
    ``resolution``), drawn by area, in the bind pose: ``x_b = (Σ_j w_j C_j)⁻¹ x_c`` with ``w``
    the learned skinning weights at the canonical point ``x_c`` and ``C_j`` the bind → Da-pose
    transforms, so that skinning them as the tracker skins the body's vertices poses the avatar
    (in the Da-pose: the canonical mesh again, normals included)."""
    model = avatar.model
    mesh = avatar.canonical_mesh(resolution)
    pick = area_weighted_vertices(torch.as_tensor(mesh.vertices), torch.as_tensor(mesh.faces), count, seed)
    canonical = torch.as_tensor(mesh.vertices[pick], dtype=torch.float32, device=avatar.device)
    normals = torch.as_tensor(mesh.vertex_normals[pick], dtype=torch.float32, device=avatar.device)
    with torch.no_grad():
        weights = model.skinning(canonical)
        to_bind = torch.linalg.inv(torch.einsum("mj,jrc->mrc", weights, torch.linalg.inv(model.canonical_inverse)))
        points = (to_bind[:, :3, :3] @ canonical[..., None])[..., 0] + to_bind[:, :3, 3]
        # the tracker turns normals by the blended linear part, as it does the body's: its inverse here
        normals = torch.nn.functional.normalize((to_bind[:, :3, :3] @ normals[..., None])[..., 0], dim=-1)
    return SkinnedSurface(joints=model.bind_joints.detach(), points=points, normals=normals, weights=weights)


def refine_poses(avatar, observations: list[Observation], options: PoseFitOptions | None = None,
                 progress: Callable[[int, int], None] | None = None,
                 should_stop: Callable[[], bool] | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """Each training frame's pose refitted on the avatar's surface from its optimised pose.

    ``observations[k]``: training frame k's observation (:func:`core.pose_init.recording_observations`;
    None: the pose stays as it is). Returns (F, 24, 3) axis-angle poses and (F, 3) pelvis
    positions (float32, camera frame), or None when ``should_stop`` said so. ``progress(done,
    total)`` after each frame.
    """
    options = refine_options(options)
    fitter = PoseFitter(avatar.body_model, options)
    tracker = GaussNewtonTracker(fitter, avatar_surface(avatar, seed=options.seed))
    poses, trans = [], []
    for k, observation in enumerate(observations):
        if should_stop is not None and should_stop():
            return None
        pose, pelvis = (value.detach().cpu().double().numpy() for value in avatar.frame_pose(k))
        start = FrameState(Rotation.from_rotvec(pose[0]).as_matrix(), pose[1:].copy(), pelvis.copy())
        state = start if observation is None else tracker.fit_frame(observation, start, None, start=start,
                                                                     iterations=ITERATIONS)[0]
        poses.append(state.pose())
        trans.append(state.trans)
        if progress is not None:
            progress(k + 1, len(observations))
    return np.asarray(poses, np.float32), np.asarray(trans, np.float32)
