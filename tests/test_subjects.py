"""Clothed synthetic subjects: watertight, enclosing the body, pose-dependent, with a usable ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from capture.frames import CaptureError
from capture.mkv_reader import MkvReader
from capture.subjects import BodySubject, _canonical_to_world, capture_routine_motion, garments_for
from capture.synthetic import SensorNoise, SyntheticSource, load_ground_truth, write_synthetic_capture
from core.body.body_sdf import BodySDF
from core.body.skeleton import JOINT_INDEX as J
from core.motion.motion import Motion, load_motion

RESOLUTION = 128  # 12.5 mm voxels: fast templates for tests (cached on disk after the first build)
VOXEL = 0.0135


def a_pose_with(**bends: tuple[str, float]) -> np.ndarray:
    """(24, 3) the first pose of the shipped turn (an A-pose) with extra joint rotations
    ``joint=(axis, radians)`` about a canonical axis ('x', 'y' or 'z')."""
    pose = load_motion("turn").poses[0].copy()
    for joint, (axis, angle) in bends.items():
        extra = Rotation.from_euler(axis, angle)
        pose[J[joint]] = (extra * Rotation.from_rotvec(pose[J[joint]])).as_rotvec()
    return pose


def motion_of(*poses: np.ndarray) -> Motion:
    trans = np.tile(load_motion("turn").trans[:1], (len(poses), 1))
    return Motion(np.stack(poses), trans, 30.0, "test")


# An elbow, a knee and a hip well bent; a long skirt drapes over a thigh raised up to ~30°.
BENT = dict(left_elbow=("y", 1.3), right_knee=("x", 1.2), left_hip=("x", -0.5))
POSES = motion_of(a_pose_with(), a_pose_with(**BENT), a_pose_with(**BENT))


@pytest.fixture(scope="module", params=["skirt", "top", "trousers"])
def clothed(request) -> BodySubject:
    return BodySubject(POSES, garments=garments_for(request.param), resolution=RESOLUTION)


@pytest.fixture(scope="module")
def routine_subjects() -> dict[str, BodySubject]:
    motion = capture_routine_motion()
    return {name: BodySubject(motion, garments=garments_for(name), resolution=RESOLUTION)
            for name in ("skirt", "top", "trousers")}


def body_vertices(subject: BodySubject, index: int) -> np.ndarray:
    """(V, 3) the plain body under the clothes of frame ``index``, canonical frame."""
    with torch.no_grad():
        out = subject.body(torch.as_tensor(subject.poses[index], dtype=torch.float32)[None],
                           torch.as_tensor(subject.trans[index], dtype=torch.float32)[None],
                           torch.as_tensor(subject.phenotype, dtype=torch.float32))
    return out.vertices[0].double().numpy()


def clothed_sdf(subject: BodySubject, vertices: np.ndarray, points: np.ndarray) -> np.ndarray:
    return BodySDF(vertices, subject.template.faces).signed_distance(torch.as_tensor(points)).numpy()


# ---------------------------------------------------------------------------- geometry
@pytest.mark.parametrize("frame", [0, 50, 100, 200, 300])
def test_every_frame_is_one_closed_surface(routine_subjects, frame):
    for name, subject in routine_subjects.items():
        mesh = trimesh.Trimesh(subject.mesh(frame).vertices, subject.template.faces, process=False)
        assert mesh.is_watertight and mesh.is_winding_consistent, name
        assert mesh.body_count == 1, name


COVERED = {"skirt": ("left_hip", "right_hip"), "thick_top": ("spine2", "spine3", "left_elbow"),
           "trousers": ("left_knee", "right_knee")}  # body parts well inside each garment


def test_garments_lie_outside_the_body(clothed):
    for index in (0, 1):
        dominant = clothed.body.skinning_weights.numpy().argmax(axis=1)
        hands = np.isin(dominant, [J["left_hand"], J["right_hand"]])
        body = body_vertices(clothed, index)[~hands]  # fingers are thinner than the test's voxels
        distance = clothed_sdf(clothed, clothed.canonical_vertices(index), body)
        assert distance.max() < VOXEL  # bare skin is re-meshed within a voxel, the rest is inside
        covered = np.isin(dominant[~hands], [J[name] for name in COVERED[clothed.garments[0].kind]])
        assert np.median(distance[covered]) < -0.012  # under the garment: its thickness away


def test_the_skirt_bridges_the_legs_and_trousers_do_not(routine_subjects):
    for index in (0, 100, 250):
        for name, inside in (("skirt", True), ("trousers", False)):
            subject = routine_subjects[name]
            joints = subject.joints[index]
            between_knees = (joints[J["left_knee"]] + joints[J["right_knee"]]) / 2
            distance = clothed_sdf(subject, subject.canonical_vertices(index), between_knees[None])[0]
            assert (distance < 0) == inside, (name, index, distance)


def test_shape_depends_on_the_pose_beyond_skinning(clothed):
    """Same joint angles → same garment; other elbow/knee/hip angles → other folds than plain LBS gives."""
    beyond_lbs = [clothed.pose_template(clothed.poses[i], clothed.joint_transforms[i], clothed.joints[i])
                  - clothed.pose_template(clothed.poses[i], clothed.joint_transforms[i], clothed.joints[i],
                                          deform=False) for i in range(3)]
    np.testing.assert_array_equal(beyond_lbs[1], beyond_lbs[2])
    change = np.linalg.norm(beyond_lbs[1] - beyond_lbs[0], axis=1)
    assert change.max() > 0.008
    assert np.mean(change > 0.002) > 0.01


def test_the_plain_body_is_exactly_the_body_model():
    subject = BodySubject(POSES)
    np.testing.assert_allclose(subject.canonical_vertices(1), body_vertices(subject, 1), atol=1e-5)
    first = subject.mesh(0).vertices
    assert first[:, 2].min() == pytest.approx(0.0, abs=1e-6)  # soles on the floor (world z up)
    assert first[:, 1].min() < -0.1 and 1.5 < first[:, 2].max() < 1.9  # toes and nose towards −y


# ---------------------------------------------------------------------------- ground truth
def test_ground_truth_pose_is_the_rendered_body_in_the_camera_frame(routine_subjects):
    subject = routine_subjects["top"]
    source = SyntheticSource(subject, noise=SensorNoise.none(), render_color=False)
    for index in (0, 100):
        truth = source.ground_truth(index)
        body = truth.body
        with torch.no_grad():
            out = subject.body(torch.as_tensor(body.pose, dtype=torch.float32)[None],
                               torch.as_tensor(body.trans, dtype=torch.float32)[None],
                               torch.as_tensor(body.phenotype, dtype=torch.float32))
        np.testing.assert_allclose(out.joints[0].numpy(), body.joints, atol=2e-4)
        np.testing.assert_allclose(body.trans, body.joints[J["pelvis"]], atol=1e-6)
        depth = source.frame(index).depth / 1000.0
        uv, inside = source.calibration.depth.project(body.joints)
        assert inside.all()
        u, v = np.rint(uv).astype(int).T
        z = body.joints[:, 2]
        # Near each joint's pixel (±3 px: thin wrists) the person is seen, at or in front of the joint
        # (the floor or a wall behind it could only read deeper: every joint is above the floor).
        in_front = np.array([np.any((patch > 0) & (patch < zj + 0.01)) for zj, patch in
                             zip(z, (depth[y - 3:y + 4, x - 3:x + 4] for x, y in zip(u, v)))])
        assert in_front.all(), np.array(list(J))[~in_front]


def test_routine_turns_once_while_moving_arms_and_legs():
    motion = capture_routine_motion()
    yaw = np.unwrap(Rotation.from_rotvec(motion.poses[:, 0]).as_euler("YXZ")[:, 0])
    assert abs(yaw[-1] - yaw[0]) == pytest.approx(2 * np.pi, abs=0.05)
    assert np.ptp(np.linalg.norm(motion.poses[:, J["left_shoulder"]], axis=1)) > 0.5
    assert np.ptp(np.linalg.norm(motion.poses[:, J["right_knee"]], axis=1)) > 0.3


def test_write_synthetic_capture_round_trips(tmp_path):
    calls = []
    out = tmp_path / "clip.mkv"
    summary = write_synthetic_capture(out, "trousers", "routine", num_frames=3, noise=False,
                                      resolution=RESOLUTION, progress=lambda done, total: calls.append((done, total)))
    assert calls == [(1, 3), (2, 3), (3, 3)] and summary.frames == 3
    reader = MkvReader(out)
    assert reader.frame_count == 3
    truth = load_ground_truth(summary.ground_truth)
    assert len(truth) == 3 and truth.vertices.shape[0] == 3 and truth.faces.shape[1] == 3
    assert trimesh.Trimesh(truth.vertices[2], truth.faces, process=False).is_watertight
    assert truth.info["subject"] == "trousers" and truth.fps == 30.0
    subject = BodySubject("routine", garments=garments_for("trousers"), num_frames=3, resolution=RESOLUTION)
    expected = SyntheticSource(subject).ground_truth(2)
    np.testing.assert_allclose(truth.vertices[2], expected.vertices, atol=1e-5)
    np.testing.assert_allclose(truth.joints[2], expected.body.joints)
    frame = reader.frame(2)
    uv, _ = reader.calibration.depth.project(truth.joints[2][[J["pelvis"]]])
    u, v = np.rint(uv[0]).astype(int)
    assert abs(frame.depth[v, u] / 1000.0 - truth.joints[2][J["pelvis"], 2]) < 0.25


# ---------------------------------------------------------------------------- bad input
def test_bad_input_raises_one_sentence(tmp_path):
    with pytest.raises(CaptureError, match="Unknown synthetic subject 'cape'"):
        garments_for("cape")
    with pytest.raises(CaptureError, match="phenotype 'size'"):
        BodySubject(POSES, phenotype={"size": 0.5})
    with pytest.raises(CaptureError, match="motion cannot be used"):
        BodySubject("no_such_motion")
    with pytest.raises(CaptureError, match="poses.npz, faces.npy, vertices.npy, meta.json missing"):
        load_ground_truth(tmp_path)
    with pytest.raises(CaptureError, match="does not exist"):
        write_synthetic_capture(tmp_path / "missing" / "clip.mkv", "body")


SCAN = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "bodies" / "scan_man_cc-by.obj"


@pytest.mark.skipif(not SCAN.exists(), reason="the scanned body is not at ../shared/data/bodies (shared/ absent)")
def test_a_scanned_body_is_rigged_with_its_own_skeleton_and_poses_like_ours():
    from capture.arm_motions import arm_style_motion
    from capture.scan_subject import ScanSubject

    rest = ScanSubject(SCAN, motion=Motion(np.zeros((1, 24, 3)), np.zeros((1, 3)), 30.0, "rest"))
    scan = trimesh.load(SCAN, process=False, force="mesh")
    world = rest.mesh(0).vertices
    np.testing.assert_allclose(world - world.mean(0), _canonical_to_world(np.asarray(scan.vertices))
                               - _canonical_to_world(np.asarray(scan.vertices)).mean(0), atol=1e-6)  # T-pose kept
    joints = rest.body_pose(0).joints
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(world.astype(np.float32), rest.faces.astype(np.uint32))
    depth = scene.compute_signed_distance(joints.astype(np.float32)).numpy()
    assert (depth < 0.01).all() and np.median(depth) < -0.02  # in its own limbs (wrists, ankles: at the skin)
    bent = ScanSubject(SCAN, motion=arm_style_motion("elbows_forward", num_frames=1), num_frames=1)
    wrist, elbow = J["left_wrist"], J["left_elbow"]
    forearm = bent.body_pose(0).joints[wrist] - bent.body_pose(0).joints[elbow]
    assert forearm[1] < -0.05  # the forearm points forwards (world −y, towards the camera)


@pytest.mark.skipif(not SCAN.exists(), reason="the scanned body is not at ../shared/data/bodies (shared/ absent)")
def test_a_capture_of_a_scanned_body_holds_the_scan_as_its_ground_truth(tmp_path):
    """``write_synthetic_capture(scan=…)``: the scan's mesh and its own skeleton's joints in the
    ground truth (what fit_bench's ``--scan`` evaluates against); garments on a scan are refused."""
    summary = write_synthetic_capture(tmp_path / "scan.mkv", "body", "routine", num_frames=1, scan=SCAN)
    truth = load_ground_truth(summary.path)
    scan = trimesh.load(SCAN, process=False, force="mesh")
    assert truth.vertices.shape == (1, len(scan.vertices), 3) and truth.joints.shape == (1, 24, 3)
    assert np.linalg.norm(truth.vertices[0] - truth.joints[0, J["pelvis"]], axis=1).min() < 0.2  # its own pelvis
    with pytest.raises(CaptureError, match="scanned body"):
        write_synthetic_capture(tmp_path / "dressed.mkv", "trousers", num_frames=1, scan=SCAN)
