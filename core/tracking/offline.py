"""Offline arm tracking: what a clip tracked both ways knows that one forward pass does not.

The tracker (:mod:`core.tracking`) runs forwards, so an arm it lost stays lost until it is found
again, and an arm the camera cannot see (the far arm side-on) is held or mirrored from the seen
one. The second, backward pass of :func:`core.tracking.pose_init.fit_pose_track` (``backward_pass``)
gives each frame a second estimate and the frames after it, so:

* **per-arm choice** (:func:`combine_passes`): each frame takes the two passes' poses halfway
  (their lags behind the motion cancel), but an arm whose forward or backward pose lies nearer the
  detector's sure 2-D keypoints, or without them explains the depth better
  (:meth:`core.tracking.gauss_newton.GaussNewtonTracker.cost_mm`) than the halfway one, takes
  that pass's pose: a forearm the forward pass lost for a run of frames, the backward pass,
  coming from a later frame where it is right, often has;
* **hidden arms interpolated in time** (:func:`interpolate_hidden_arms`): where the camera does
  not see an arm (:func:`arm_seen`), its joint rotations are slerped between the nearest frames on
  either side where it is seen, instead of the tracker's held or mirrored guess.

All poses here are local axis-angle rotations of joints 1..23 (:class:`core.tracking.gauss_newton.FrameState`,
depth-camera frame for the root). Figures: ``docs/experiments/arm-tracking.md#offline``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from core.body.joints import JOINT_INDEX
from core.tracking.arms import ARM_SIDES, with_arm
from core.tracking.fitter import PoseFitter
from core.tracking.gauss_newton import FitResult, FrameState, midway
from core.tracking.observation import Observation, sided_keypoints

ARM_JOINTS = {side: [JOINT_INDEX[f"{side}_{part}"] for part in ("shoulder", "elbow", "wrist", "hand")]
              for side in ARM_SIDES}
"""Joints (0..23) of each arm, from the shoulder down (their rotations are chosen and interpolated)."""


_SAME_ARM_RAD = 0.05  # passes whose arm joints all agree this closely (radians) are not compared
KEYPOINT_MARGIN_RAD = 0.005
"""How much nearer (radians, ~3 colour pixels) the sure 2-D keypoints' rays must find another candidate arm
than the depth cost's choice to take it: below that the detector's own offsets would decide (on the routine,
where the passes agree on the arms, a margin of 0 cost 0.3 mm; docs/experiments/arm-tracking.md#judge)."""


def combine_passes(fitter: PoseFitter, observation: Observation, forward: FitResult,
                   backward: FitResult) -> FitResult:
    """One frame's fit from its forward and backward fits (one-row results): halfway
    (:func:`core.tracking.gauss_newton.midway`), each arm where the passes disagree taken from the
    pass whose arm lowers the frame's cost (:meth:`core.tracking.gauss_newton.GaussNewtonTracker.cost_mm`)
    most below the halfway arm's, where by more than ``arm_switch_margin_mm``, unless the forward, backward
    or halfway arm's elbow and wrist lie more than :data:`KEYPOINT_MARGIN_RAD` nearer the sure 2-D
    keypoints' rays (:func:`_keypoint_angles`): then the nearest; with its residual (mm)."""
    tracker = fitter._tracker
    assert tracker is not None  # the passes were tracked by it
    passes = (FrameState.of(forward, 0), FrameState.of(backward, 0))
    state = midway(*passes)
    margin = fitter.options.arm_switch_margin_mm
    if margin is None:
        return fitter.midway(observation, forward, backward)
    observation = sided_keypoints(observation, tracker.posed(state).joints)
    cost: float | None = None
    for side in ARM_SIDES:
        rows = np.array(ARM_JOINTS[side]) - 1
        first, second = (Rotation.from_rotvec(state.local[rows]) for state in passes)
        turn = (first.inv() * second).magnitude()
        if turn.max() < _SAME_ARM_RAD:
            continue
        candidates = [dataclasses.replace(state, local=with_arm(state.local, source.local, side)) for source in passes]
        cost = tracker.cost_mm(state, observation) if cost is None else cost
        costs = [tracker.cost_mm(candidate, observation) for candidate in candidates]
        best = int(np.argmin(costs))
        options = [state, *candidates]  # halfway, forward, backward
        chosen = 1 + best if costs[best] < cost - margin else 0
        off_keypoints = _keypoint_angles(fitter, observation, options, side)
        if off_keypoints is not None and off_keypoints.min() < off_keypoints[chosen] - KEYPOINT_MARGIN_RAD:
            chosen = int(np.argmin(off_keypoints))
        if chosen:
            state, cost = options[chosen], None
    return fitter._result_of(state, tracker.residual_mm(state, observation))


def _keypoint_angles(fitter: PoseFitter, observation: Observation, states: list[FrameState],
                     side: str) -> np.ndarray | None:
    """(S,) mean angle (radians) between the ``side`` arm's elbow and wrist of each state and the
    colour camera's rays through their sure 2-D keypoints (:class:`core.tracking.observation.KeypointRays`),
    over the joints that have one; None where neither has. The depth cannot tell a forearm against the
    torso, or cut off from the person's points, from a wrong one; the detector's image can."""
    rays = observation.keypoint_rays
    joints = [JOINT_INDEX[f"{side}_elbow"], JOINT_INDEX[f"{side}_wrist"]]
    if rays is None or not np.isfinite(rays.directions[joints]).any():
        return None
    assert fitter._tracker is not None  # the passes were tracked by it
    angles = np.stack([rays.angles(fitter._tracker.posed(state).joints)[joints] for state in states])
    return np.nanmean(angles, axis=1)


def halfway_seen(fitter: PoseFitter, observation: Observation, forward: FitResult, backward: FitResult) -> np.ndarray:
    """:func:`arm_seen` of the pose halfway between a frame's two passes, which on the tune split told
    the hidden runs apart better than the chosen pose's."""
    return arm_seen(fitter, midway(FrameState.of(forward, 0), FrameState.of(backward, 0)), observation)


def arm_seen(fitter: PoseFitter, state: FrameState, observation: Observation) -> np.ndarray:
    """(2,) share, 0..1, of each arm (:data:`core.tracking.arms.ARM_SIDES` order) that the camera sees as
    ``state`` poses it (:meth:`core.tracking.gauss_newton.GaussNewtonTracker.seen_fraction` of its shoulder)."""
    assert fitter._tracker is not None  # the track's frames were fitted by it
    fractions = fitter._tracker.seen_fractions(state, observation)
    return np.array([fractions[ARM_JOINTS[side][0] - 1] for side in ARM_SIDES])


def interpolate_hidden_arms(poses: np.ndarray, seen: np.ndarray, max_gap: int) -> np.ndarray:
    """Poses (N, 24, 3) axis-angle whose arms are slerped, joint by joint, across each run of frames
    where ``seen`` (N, 2) bool (per :data:`core.tracking.arms.ARM_SIDES` arm) is False between two
    frames where it is True, for runs of at most ``max_gap`` frames; runs at the clip's ends,
    longer ones and the other joints are left as they are. A copy."""
    poses = poses.copy()
    times = np.arange(len(poses), dtype=np.float64)
    for column, side in enumerate(ARM_SIDES):
        known = np.flatnonzero(seen[:, column])
        gaps = [(before, after) for before, after in zip(known[:-1], known[1:]) if 1 < after - before <= max_gap + 1]
        for before, after in gaps:
            inside = times[before + 1: after]
            for joint in ARM_JOINTS[side]:
                ends = Rotation.from_rotvec(poses[[before, after], joint].astype(np.float64))
                poses[before + 1: after, joint] = Slerp([before, after], ends)(inside).as_rotvec()
    return poses


def hidden_arms_interpolated(poses: np.ndarray, seen_share: np.ndarray, fitter: PoseFitter) -> np.ndarray:
    """:func:`interpolate_hidden_arms` of consecutive fitted poses (N, 24, 3) with their arms' seen
    shares (N, 2) (:func:`arm_seen`), by the fitter's ``interpolated_arm_seen`` and ``interpolated_arm_gap``."""
    options = fitter.options
    return interpolate_hidden_arms(poses, seen_share >= options.interpolated_arm_seen, options.interpolated_arm_gap)
