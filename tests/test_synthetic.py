"""The synthetic RGB-D source: exact geometry, a sensor-like noise model, ground truth."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from scipy import ndimage

from capture.calibration import kinect_like_calibration
from capture.frames import CaptureError, RGBDFrame
from capture.source import FrameSource
from capture.subjects import BodySubject
from capture.synthetic import Backdrop, CameraPlacement, SensorNoise, SubjectMesh, SyntheticSource

CALIBRATION = kinect_like_calibration()


class PlaneSubject:
    """A 5 m square ``distance_m`` in front of a camera placed as ``CameraPlacement(tilt_deg=0)``.

    It faces the camera, turned by ``turn_deg`` about the vertical axis through its centre.
    A negative distance puts it behind the camera: nothing of it is seen.
    """

    def __init__(self, distance_m: float, turn_deg: float = 0.0) -> None:
        centre = np.array([0.0, -CameraPlacement().distance_m + distance_m, 1.0])
        x, z = np.meshgrid([-2.5, 2.5], [-2.5, 2.5])
        square = np.stack([x.ravel(), np.zeros(4), z.ravel()], axis=-1)
        c, s = np.cos(np.radians(turn_deg)), np.sin(np.radians(turn_deg))
        self.vertices = square @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]).T + centre

    def __len__(self) -> int:
        return 1

    def mesh(self, index: int) -> SubjectMesh:
        return SubjectMesh(self.vertices, np.array([[0, 1, 2], [1, 3, 2]]), np.full((4, 3), 0.5))


@pytest.fixture(scope="module")
def subject() -> BodySubject:
    return BodySubject("turn", num_frames=8)


@pytest.fixture(scope="module")
def noisy(subject) -> SyntheticSource:
    return SyntheticSource(subject, seed=3)


@pytest.fixture(scope="module")
def clean(subject) -> SyntheticSource:
    return SyntheticSource(subject, noise=SensorNoise.none())


@pytest.fixture(scope="module")
def noisy_frame(noisy) -> RGBDFrame:
    return noisy.frame(1)


@pytest.fixture(scope="module")
def clean_frame(clean) -> RGBDFrame:
    return clean.frame(1)


def depth_points(depth_mm: np.ndarray) -> np.ndarray:
    """``(h, w, 3)`` depth-camera points (m) of a depth image; z = 0 where depth is 0."""
    rays = np.concatenate([CALIBRATION.depth.ray_table, np.ones(depth_mm.shape + (1,), np.float32)], axis=-1)
    return rays * (depth_mm[..., None] / 1000.0)


def distance_to_mesh(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def person_mask(source: SyntheticSource, frame: RGBDFrame) -> np.ndarray:
    """Pixels whose unprojected depth lies within 1 mm of the ground-truth mesh."""
    truth = source.ground_truth(frame.index)
    points = depth_points(frame.depth).reshape(-1, 3)
    near = distance_to_mesh(points, truth.vertices, truth.faces) < 1e-3
    return near.reshape(frame.depth.shape) & (frame.depth > 0)


def world_height(source: SyntheticSource, depth_mm: np.ndarray) -> np.ndarray:
    """``(h, w)`` world z (m) of each depth pixel."""
    world_to_camera = source.ground_truth(0).world_to_camera
    points = depth_points(depth_mm)
    return ((points - world_to_camera[:3, 3]) @ world_to_camera[:3, :3])[..., 2]


# ---------------------------------------------------------------------------- frames
def test_frames_have_the_kinect_layout(noisy, noisy_frame):
    assert isinstance(noisy, FrameSource)
    assert len(noisy) == 8 and noisy.fps == 30
    assert noisy_frame.depth.dtype == np.uint16 and noisy_frame.depth.shape == (576, 640)
    assert noisy_frame.color.dtype == np.uint8 and noisy_frame.color.shape == (720, 1280, 3)
    assert noisy_frame.index == 1 and noisy_frame.timestamp_us == 33333
    assert noisy.frame(3).timestamp_us == 100000


def test_iteration_yields_every_frame_in_order_without_colour(subject):
    with SyntheticSource(subject, render_color=False) as source:
        frames = list(source)
    assert [f.index for f in frames] == list(range(8))
    assert all(f.color is None for f in frames)
    with pytest.raises(CaptureError, match="closed"):
        source.frame(0)


def test_clean_depth_lies_on_the_ground_truth_mesh(clean, clean_frame):
    truth = clean.ground_truth(1)
    uv, inside = CALIBRATION.depth.project(truth.vertices)
    pixels = np.rint(uv[inside]).astype(int)
    z_vertex = truth.vertices[inside, 2]
    z_pixel = clean_frame.depth[pixels[:, 1], pixels[:, 0]] / 1000.0
    above_floor = world_height(clean, clean_frame.depth)[pixels[:, 1], pixels[:, 0]] > 0.01
    on_body = (z_pixel > 0) & (np.abs(z_pixel - z_vertex) < 0.03) & above_floor  # the pixel shows this vertex's part
    assert on_body.sum() > 3000
    u, v = pixels[on_body].T
    points = depth_points(clean_frame.depth)[v, u]
    assert distance_to_mesh(points, truth.vertices, truth.faces).max() < 1e-3


def test_ground_truth_is_the_subject_seen_from_the_camera(clean, subject):
    truth = clean.ground_truth(2)
    world = subject.mesh(2).vertices
    R, t = truth.world_to_camera[:3, :3], truth.world_to_camera[:3, 3]
    np.testing.assert_allclose(truth.vertices, world @ R.T + t)
    np.testing.assert_allclose(-R.T @ t, [0.0, -2.2, 1.0], atol=1e-12)  # the camera's world position
    assert (R @ [0, 0, 1.0])[1] < -0.99  # world up is image up
    world_body = subject.mesh(2).pose["body"]
    np.testing.assert_allclose(truth.body.joints, world_body.joints @ R.T + t)
    np.testing.assert_allclose(truth.body.trans, R @ world_body.trans + t)


# ---------------------------------------------------------------------------- subject
def test_default_subject_is_the_turn_on_our_skeleton_standing_on_the_floor():
    source = SyntheticSource(num_frames=4)
    assert isinstance(source.subject, BodySubject) and source.subject.motion.name == "turn"
    assert len(source) == 4 and not source.subject.garments
    first = source.subject.mesh(0).vertices
    assert first[:, 2].min() == pytest.approx(0.0, abs=1e-6)
    assert 1.5 < first[:, 2].max() < 1.9
    assert first[:, 1].min() < -0.1  # facing the camera (−y): the toes and the nose
    assert source.ground_truth(0).body.pose.shape == (24, 3)


def test_subject_rejects_an_unknown_phenotype():
    with pytest.raises(CaptureError, match="phenotype 'size'"):
        BodySubject(num_frames=2, phenotype={"size": 0.5})


# ---------------------------------------------------------------------------- noise
def test_same_seed_same_frames_other_seed_other_noise(noisy, subject):
    again = SyntheticSource(subject, seed=3)
    other = SyntheticSource(subject, seed=4)
    reference = noisy.frame(2)
    np.testing.assert_array_equal(again.frame(2).depth, reference.depth)
    np.testing.assert_array_equal(again.frame(2).color, reference.color)
    changed = other.frame(2).depth != reference.depth
    assert changed.mean() > 0.05


def test_depth_noise_grows_with_distance():
    sigmas, means = [], []
    for distance in (1.0, 3.0):
        source = SyntheticSource(PlaneSubject(distance), camera=CameraPlacement(tilt_deg=0.0),
                                 backdrop=Backdrop(floor=False), render_color=False)
        centre = source.frame(0).depth[238:338, 270:370].astype(float)
        values = centre[centre > 0] / 1000.0
        sigmas.append(values.std())
        means.append(values.mean())
    assert 0.0008 < sigmas[0] < 0.0025  # Azure Kinect: 1–2 mm at 1 m
    assert sigmas[1] > 5 * sigmas[0]  # ~z²
    np.testing.assert_allclose(means, [1.0, 3.0], atol=0.002)


def test_the_floor_is_in_the_image(clean, clean_frame):
    floor = (clean_frame.depth > 0) & (np.abs(world_height(clean, clean_frame.depth)) < 0.005)
    assert floor.sum() > 20000
    assert floor[-1].all()  # the whole bottom row, just in front of the camera


def test_grazing_surfaces_drop_out_and_facing_ones_do_not():
    renders = [SyntheticSource(PlaneSubject(2.0, turn_deg=78.0), noise=noise, camera=CameraPlacement(tilt_deg=0.0),
                               backdrop=Backdrop(floor=False), render_color=False)
               for noise in (SensorNoise.none(), None)]
    clean, noisy = (render.frame(0).depth for render in renders)
    corners = renders[0].ground_truth(0).vertices
    normal = np.cross(corners[1] - corners[0], corners[2] - corners[0])
    rays = np.concatenate([CALIBRATION.depth.ray_table, np.ones((576, 640, 1), np.float32)], axis=-1)
    angle = np.degrees(np.arccos(np.abs(rays @ normal) / np.linalg.norm(rays, axis=-1) / np.linalg.norm(normal)))
    plane = ndimage.binary_erosion(clean > 0, iterations=2)
    assert (plane & (angle > 82)).sum() > 1000 and (plane & (angle < 65)).sum() > 1000
    assert (noisy[plane & (angle > 82)] == 0).mean() > 0.7
    assert (noisy[plane & (angle < 65)] == 0).mean() < 0.02


def test_edges_lose_pixels_and_fly_between_person_and_background(subject):
    wall = Backdrop(back_wall_m=1.0)
    clean_depth = SyntheticSource(subject, noise=SensorNoise.none(), backdrop=wall, render_color=False).frame(0).depth
    noisy_depth = SyntheticSource(subject, backdrop=wall, render_color=False).frame(0).depth
    z = clean_depth / 1000.0
    near, far = ndimage.minimum_filter(z, size=3), ndimage.maximum_filter(z, size=3)
    silhouette = (clean_depth > 0) & (near > 0) & (far - near > 0.5)  # person against the wall
    assert silhouette.sum() > 500
    measured = noisy_depth / 1000.0
    flying = silhouette & (measured > near + 0.05) & (measured < far - 0.05)
    assert flying.sum() > 0.1 * silhouette.sum()
    assert (noisy_depth[silhouette] == 0).mean() > 0.15
    flat = ndimage.maximum_filter(z, 7) - ndimage.minimum_filter(z, 7) < 0.02
    smooth = ndimage.binary_erosion(clean_depth > 0, iterations=3) & flat
    assert (noisy_depth[smooth] == 0).mean() < 0.02


def test_noise_stays_within_the_sensor_range_and_near_the_truth(clean_frame, noisy_frame):
    assert noisy_frame.depth[noisy_frame.depth > 0].min() >= 500
    assert noisy_frame.depth.max() <= 3860
    differs = (clean_frame.depth > 0) & (noisy_frame.depth > 0)
    error = np.abs(clean_frame.depth[differs].astype(int) - noisy_frame.depth[differs])
    assert np.median(error) <= 10  # mm, at 1.5–3.9 m


# ---------------------------------------------------------------------------- colour
def test_colour_shows_the_person_where_the_depth_does(clean, clean_frame):
    empty = SyntheticSource(PlaneSubject(-1.0), noise=SensorNoise.none()).frame(0).color.astype(int)
    person = ndimage.binary_erosion(person_mask(clean, clean_frame), iterations=3)
    v, u = np.nonzero(person)
    assert len(u) > 3000
    points = depth_points(clean_frame.depth)[v, u]
    uv, inside = CALIBRATION.color.project(CALIBRATION.depth_to_color(points))
    assert inside.all()
    cu, cv = np.rint(uv).astype(int).T
    difference = np.abs(clean_frame.color[cv, cu].astype(int) - empty[cv, cu]).sum(axis=-1)
    assert (difference > 30).mean() > 0.97
    assert np.abs(clean_frame.color.astype(int) - empty).sum(axis=-1).astype(bool).mean() < 0.2


# ---------------------------------------------------------------------------- bad input
class BrokenSubject(PlaneSubject):
    def mesh(self, index: int) -> SubjectMesh:
        return SubjectMesh(self.vertices, np.array([[0, 1, 7]]), np.full((4, 3), 0.5))


def test_bad_subject_and_index_raise_one_sentence():
    source = SyntheticSource(BrokenSubject(1.0))
    with pytest.raises(CaptureError, match="BrokenSubject is malformed: faces index vertices"):
        source.frame(0)
    with pytest.raises(CaptureError, match="out of range"):
        source.frame(1)
