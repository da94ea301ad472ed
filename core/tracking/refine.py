"""Pose refinement against a fitted avatar: the training frames tracked again on its own surface.

The pose tracker (:mod:`core.tracking.gauss_newton`) fits the body model with a clothing thickness per body
part. Loose clothing is no offset of the body, and one view cannot tell a thicker garment from
a body farther away, so its poses carry offsets per body part (trousers: pelvis and hips ~7 mm
too far along the camera rays, knees ~5 mm too near) that the fit's pose corrections barely
undo: they follow the gradient of the on-surface SDF, which a shape fused from those very poses
already explains. A first fit learns the clothed surface; the same Gauss–Newton tracker with that
surface as its body (the canonical mesh unposed to the bind pose by the learned skinning, no
thickness to trade for distance, the tracker's silhouette and free-space terms intact) refits
each training frame's pose from its optimised one, and a second fit starts from those poses.

Frames: observed points in the depth-camera frame, canonical points in :mod:`core.body.skeleton`'s
(metres throughout).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from core.tracking.arms import ARM_SIDES, first_arm_hypotheses, mirrored_arms, with_arm
from core.tracking.fitter import PoseFitter
from core.tracking.gauss_newton import FrameState, GaussNewtonTracker
from core.tracking.observation import Observation
from core.tracking.options import PoseFitOptions
from core.tracking.surface import SkinnedSurface, area_weighted_vertices

SURFACE_POINTS = 2000  # avatar surface points the tracker fits (the body model's subset: PoseFitOptions.body_points)
SURFACE_RESOLUTION = 128  # the canonical mesh they are drawn from
ITERATIONS = 8  # Gauss–Newton iterations per frame, from the optimised pose
NEIGHBOURS = 2  # training frames on each side whose optimised arms are a frame's limb candidates
SCREEN_ITERATIONS = 2  # Gauss–Newton iterations of each limb candidate before the best goes on
CANDIDATE_MARGIN = 0.03  # a limb candidate replaces the refit arm only when it lowers the cost by this share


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


def refine_poses(avatar, observations: list[Observation | None], options: PoseFitOptions | None = None,
                 progress: Callable[[int, int], None] | None = None,
                 should_stop: Callable[[], bool] | None = None,
                 limb_candidates: bool = True) -> tuple[np.ndarray, np.ndarray] | None:
    """Each training frame's pose refitted on the avatar's surface from its optimised pose.

    ``observations[k]``: training frame k's observation (:func:`core.tracking.pose_init.recording_observations`;
    None: the pose stays as it is). With ``limb_candidates``, each arm may also be replaced by a
    candidate the surface explains clearly better (:func:`_best_arms`): the fit's gradients only
    nudge a limb, and cannot move one the tracker put on the wrong side of the body; a second sweep,
    from the last frame back, gives each frame the refined arms of the frames after it. Returns
    (F, 24, 3) axis-angle poses and (F, 3) pelvis positions (float32, camera frame), or None when
    ``should_stop`` said so. ``progress(done, total)`` after each frame.
    """
    options = refine_options(options)
    fitter = PoseFitter(avatar.body_model, options)
    tracker = GaussNewtonTracker(fitter, avatar_surface(avatar, seed=options.seed))
    starts = [_optimised_state(avatar, k) for k in range(len(observations))]
    total = len(observations) * (2 if limb_candidates else 1)
    refined: list[FrameState] = []
    for k, observation in enumerate(observations):
        if should_stop is not None and should_stop():
            return None
        start = starts[k]
        state = start if observation is None else tracker.fit_frame(observation, start, None, start=start,
                                                                     iterations=ITERATIONS)[0]
        if observation is not None and limb_candidates:
            neighbours = refined[-NEIGHBOURS:] + starts[k + 1:k + 1 + NEIGHBOURS]
            state = _best_arms(tracker, observation, state, neighbours)
        refined.append(state)
        if progress is not None:
            progress(k + 1, total)
    for done, k in enumerate(reversed(range(len(observations))) if limb_candidates else [], len(observations) + 1):
        if should_stop is not None and should_stop():
            return None
        _sweep_back(tracker, observations, refined, k)
        if progress is not None:
            progress(done, total)
    return (np.asarray([state.pose() for state in refined], np.float32),
            np.asarray([state.trans for state in refined], np.float32))


def _optimised_state(avatar, k: int) -> FrameState:
    """Training frame k's optimised pose as a tracker state."""
    pose, pelvis = (value.detach().cpu().double().numpy() for value in avatar.frame_pose(k))
    return FrameState(Rotation.from_rotvec(pose[0]).as_matrix(), pose[1:].copy(), pelvis.copy())


def _best_arms(tracker: GaussNewtonTracker, observation: Observation, state: FrameState,
               neighbours: list[FrameState], own: bool = True) -> FrameState:
    """``state`` with each arm that leaves observed points unexplained (more than ``lost_arm_share``
    of them, :meth:`GaussNewtonTracker.stray_points`) replaced by the best of its candidates where
    that lowers the frame's cost (:meth:`GaussNewtonTracker.cost_mm`) by more than
    ``CANDIDATE_MARGIN``: the arms of the ``neighbours`` and, with ``own``, the mirror image of its
    other arm and the first frame's arm hypotheses (:func:`first_arm_hypotheses`; the draft's
    surface judges them better than the tracker's body could). Each takes ``SCREEN_ITERATIONS``
    steps, smoothed towards itself; the best goes on."""
    best, best_cost = state, tracker.cost_mm(state, observation)
    strays = tracker.stray_points(observation, state)
    for side in [side for side in ARM_SIDES if strays[side] > tracker.options.lost_arm_share * len(observation.points)]:
        sources = [neighbour.local for neighbour in neighbours]
        if own:
            sources += [mirrored_arms(best.local, best.local, [side]), *first_arm_hypotheses(side)]
        screened = []
        for source in sources:
            start = dataclasses.replace(best, local=with_arm(best.local, source, side))
            stepped, _ = tracker.fit_frame(observation, start, None, start=start, iterations=SCREEN_ITERATIONS)
            screened.append((tracker.cost_mm(stepped, observation), stepped))
        _, start = min(screened, key=lambda entry: entry[0])
        candidate, _ = tracker.fit_frame(observation, start, None, start=start, iterations=ITERATIONS)
        cost = tracker.cost_mm(candidate, observation)
        if cost < (1.0 - CANDIDATE_MARGIN) * best_cost:
            best, best_cost = candidate, cost
    return best


def _sweep_back(tracker: GaussNewtonTracker, observations: list[Observation | None], refined: list[FrameState],
                k: int) -> None:
    """Frame k's arms given the refined arms of the frames after it (:func:`_best_arms`, its own
    candidates tried already), in the sweep from the last frame to the first that follows the
    forward one: that carries a good arm into a run of wrong frames from the run's start only, this
    from its end."""
    observation = observations[k]
    if observation is not None and k + 1 < len(refined):
        refined[k] = _best_arms(tracker, observation, refined[k], refined[k + 1:k + 1 + NEIGHBOURS], own=False)
