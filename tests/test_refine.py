"""Pose refinement against a fitted avatar: its surface in the bind pose, and the refit poses."""

from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from capture.synthetic import SyntheticSource
from core.avatar.avatar import Avatar
from core.body import skeleton
from core.body.body import BodyModel
from core.body.skeleton import JOINT_INDEX
from core.fit.config import PRESETS
from core.fit.data import FitData
from core.fit.frameset import build_frameset
from core.fit.loop import fit
from core.model.pina import canonical_body
from core.pipeline import trained_avatar
from core.tracking.arms import arm_local
from core.tracking.fitter import PoseFitter
from core.tracking.gauss_newton import FrameState, GaussNewtonTracker
from core.tracking.observation import make_observation
from core.tracking.options import PoseFitOptions
from core.tracking.pointcloud import person_cloud_and_floor
from core.tracking.refine import avatar_surface, refine_poses

TINY = PRESETS["tiny"]


@pytest.fixture(scope="module")
def frames():
    """Four synthetic frames of a plain body (no clothes), their calibration and true poses."""
    with SyntheticSource(num_frames=4, seed=3) as source:
        return ([source.frame(i) for i in range(len(source))], source.calibration,
                [source.ground_truth(i).body for i in range(len(source))])


def _avatar(frames, tmp_path, config=TINY, offset: np.ndarray | None = None) -> Avatar:
    """An avatar fitted with ``config`` to ``frames`` from their true poses plus ``offset`` (24, 3)."""
    body_model = BodyModel.load()
    frame_list, calibration, truths = frames
    frameset = build_frameset(iter(frame_list), calibration, max_points=800)
    poses = np.stack([t.pose for t in truths]) + (0.0 if offset is None else offset)
    data = FitData(frameset, np.arange(len(frame_list)), torch.tensor(poses, dtype=torch.float32),
                   torch.tensor(np.stack([t.trans for t in truths]), dtype=torch.float32),
                   canonical_body(body_model, torch.tensor(truths[0].phenotype, dtype=torch.float32)))
    list(fit(data, config, body_model, tmp_path))
    return trained_avatar(data, config, body_model, tmp_path, "cpu")


@pytest.fixture(scope="module")
def avatar(frames, tmp_path_factory) -> Avatar:
    return _avatar(frames, tmp_path_factory.mktemp("fit"))


def test_the_surface_in_the_bind_pose_skins_back_onto_the_canonical_mesh(avatar):
    """Unposed by the learned skinning and posed by the tracker's own skinning in the Da-pose,
    the surface points are the canonical mesh's vertices again, with their normals."""
    mesh = avatar.canonical_mesh(32)
    surface = avatar_surface(avatar, count=300, resolution=32)
    tracker = GaussNewtonTracker(PoseFitter(avatar.body_model), surface)
    da_pose = skeleton.canonical_pose().double().numpy()
    posed = tracker.posed(FrameState(np.eye(3), da_pose[1:], np.zeros(3)))
    assert np.abs(surface.points.numpy() - posed.points).max() > 0.05  # the bind pose is no Da-pose
    distance, nearest = cKDTree(np.asarray(mesh.vertices)).query(posed.points)
    assert distance.max() < 1e-5
    assert (np.einsum("mc,mc->m", posed.normals, mesh.vertex_normals[nearest]) > 0.999).all()


@pytest.fixture(scope="module")
def displaced_arm_avatar(frames, tmp_path_factory) -> Avatar:
    """An avatar pretrained on the body (no clothes to learn) whose training poses hold the right
    arm 0.3 rad off."""
    offset = np.zeros((24, 3))
    offset[skeleton.JOINT_INDEX["right_shoulder"], 2] = 0.3
    body_tight = replace(TINY, pretrain_iterations=600, iterations=0)  # at 300 the result swung 45-96 mm with 1e-4 rad
    return _avatar(frames, tmp_path_factory.mktemp("displaced"), body_tight, offset)


@pytest.fixture(scope="module")
def observations(frames):
    frame_list, calibration, _ = frames
    size = (calibration.depth.width, calibration.depth.height)
    result = []
    for frame in frame_list:
        cloud, floor = person_cloud_and_floor(frame, calibration)
        result.append(make_observation(cloud, PoseFitOptions(), image_size=size, depth_mm=frame.depth, floor=floor))
    return result


def _wrist_errors_mm(avatar: Avatar, truths, poses: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """(F,) mm: the right wrist of (F, 24, 3) poses against the true poses' (same pelvis positions)."""
    body = avatar.body_model
    with torch.no_grad():
        joints = body(torch.as_tensor(poses, dtype=torch.float32), torch.as_tensor(trans),
                      avatar.model_phenotype()).joints
        true = body(torch.tensor(np.stack([t.pose for t in truths]), dtype=torch.float32), torch.as_tensor(trans),
                    avatar.model_phenotype()).joints
    return 1000.0 * (joints - true)[:, skeleton.JOINT_INDEX["right_wrist"]].norm(dim=-1).numpy()


def test_refinement_on_a_body_tight_avatar_brings_a_displaced_arm_back(displaced_arm_avatar, observations, frames):
    """Refit on its own surface, each frame's displaced wrist comes more than half way back."""
    avatar, truths = displaced_arm_avatar, frames[2]
    poses, trans = refine_poses(avatar, observations)
    before = _wrist_errors_mm(avatar, truths, avatar.model.base_poses.numpy(), trans)
    after = _wrist_errors_mm(avatar, truths, poses, trans)
    assert (before > 100.0).all() and (after < 0.5 * before).all()  # 143 mm -> 23-30 mm


def test_an_arm_tracked_on_the_wrong_side_is_moved_by_the_limb_candidates(displaced_arm_avatar, observations, frames):
    """A training frame whose optimised pose holds the right arm a further 1.2 rad off: the refit
    from there alone cannot bring it back; its neighbours' arm among the limb candidates does."""
    avatar, truths = displaced_arm_avatar, frames[2]
    shoulder, wrong = skeleton.JOINT_INDEX["right_shoulder"], 1

    class WrongArm:  # the avatar, but with frame ``wrong``'s optimised right arm far off
        def __getattr__(self, name):
            return getattr(avatar, name)

        def frame_pose(self, k):
            pose, trans = avatar.frame_pose(k)
            if k == wrong:
                pose = pose.clone()
                pose[shoulder, 2] += 1.2
            return pose, trans

    alone = _wrist_errors_mm(avatar, truths, *refine_poses(WrongArm(), observations, limb_candidates=False))[wrong]
    poses, trans = refine_poses(WrongArm(), observations)
    with_candidates = _wrist_errors_mm(avatar, truths, poses, trans)
    assert alone > 200.0 and with_candidates[wrong] < 60.0, (alone, with_candidates)


def test_a_run_of_frames_with_both_forearms_bent_wrongly_is_brought_back(displaced_arm_avatar, observations, frames):
    """Training frames 0-2 whose optimised poses bend both forearms 1.5 rad forwards: frame 0's
    neighbours and mirrored arm are as wrong as its own, and the refit alone keeps the bend; the
    first frame's arm hypotheses and the sweep back from frame 3 bring every wrist back."""
    avatar, truths = displaced_arm_avatar, frames[2]
    bends = {JOINT_INDEX[f"{side}_elbow"]: arm_local(side, 0.0, elbow=1.5)[JOINT_INDEX[f"{side}_elbow"] - 1]
             for side in ("left", "right")}

    class BentForearms:  # the avatar, but with frames 0-2's optimised forearms bent
        def __getattr__(self, name):
            return getattr(avatar, name)

        def frame_pose(self, k):
            pose, trans = avatar.frame_pose(k)
            if k < 3:
                pose = pose.clone()
                for joint, bend in bends.items():
                    pose[joint] += torch.as_tensor(bend, dtype=pose.dtype)
            return pose, trans

    alone = _wrist_errors_mm(avatar, truths, *refine_poses(BentForearms(), observations, limb_candidates=False))
    with_candidates = _wrist_errors_mm(avatar, truths, *refine_poses(BentForearms(), observations))
    assert alone[0] > 150.0 and (with_candidates < 60.0).all(), (alone, with_candidates)
