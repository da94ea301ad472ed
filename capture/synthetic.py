"""Synthetic RGB-D frames: a body raycast into a Kinect-like depth and colour camera.

For tests, demos and benchmarks: every frame comes with its ground truth (the mesh in the
depth-camera frame and the pose that made it), and the same seed gives identical frames.

Frames, everywhere in this module:

* **world**: metres, z up, the floor is z = 0, the person stands at the origin facing −y
  (Anny's own orientation), their left towards +x;
* **depth camera**: metres, x right, y down, z forward (the calibration's frame);
  ``CameraPlacement`` maps world → depth camera;
* **colour camera**: ``x_color = R x_depth + t`` (the calibration's extrinsics).

Rendering: depth rays come from ``calibration.depth.ray_table`` (undistorted x/z, y/z per
pixel) and colour rays from ``calibration.color.ray_table`` moved into the depth frame by
the extrinsics, so renders agree with the calibration exactly, distortion included. The
subject is raycast with Open3D (``RaycastingScene``) inside its bounding box in each
image; the floor and the optional back wall are planes intersected analytically. The
sensor's imperfections are added by :mod:`capture.synthetic_noise`.

Subjects are pluggable through :class:`MeshSequence` (see :mod:`capture.subjects`); the
default is a plain :class:`~capture.subjects.BodySubject` playing the shipped ``turn``
motion, the capture routine: facing the camera in an A-pose, one slow 360° turn. A subject
whose meshes carry a :class:`~capture.subjects.BodyPose` (``pose["body"]``, world frame)
gets it back in the depth-camera frame in :attr:`GroundTruth.body`.

:func:`write_synthetic_capture` writes a whole capture: the ``.mkv`` and, next to it, its
ground truth (``F_gt/``), read back by :func:`load_ground_truth`.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import open3d as o3d

from capture.calibration import Calibration, CameraIntrinsics, kinect_like_calibration
from capture.frames import CaptureError, RGBDFrame
from capture.sensors import sensor_model
from capture.subjects import BodyPose, BodySubject, MeshSequence, SubjectMesh, garments_for
from capture.synthetic_noise import SensorNoise, noisy_color, noisy_depth_mm
from capture.textures import ColorDrift, SurfaceAppearance
from core.motion.motion import Motion

__all__ = ["Backdrop", "BodyPose", "CameraPlacement", "GroundTruth", "GroundTruthSequence", "MeshSequence",
           "SensorNoise", "SubjectMesh", "SynthSummary", "SyntheticSource", "load_ground_truth",
           "write_synthetic_capture"]

# Labels of what a pixel's ray hits of the backdrop.
_NOTHING, _FLOOR, _WALL = 0, 1, 2


def _rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _rigid(rotation: np.ndarray, translation: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = rotation, translation
    return matrix


# ---------------------------------------------------------------------------- scene
@dataclass(frozen=True)
class CameraPlacement:
    """Where the Kinect stands in the world frame.

    The camera is ``distance_m`` (horizontally) from the world origin, ``height_m`` above
    the floor, at ``azimuth_deg`` counter-clockwise (seen from above) from the −y axis,
    looking horizontally at the vertical axis through the origin and then pitched down by
    ``tilt_deg``.
    """

    distance_m: float = 2.2
    height_m: float = 1.0
    tilt_deg: float = 5.0
    azimuth_deg: float = 0.0

    def world_to_camera(self) -> np.ndarray:
        """``(4, 4)`` rigid transform, world (z up) → depth camera (x right, y down, z forward)."""
        turn = _rotation_z(np.radians(self.azimuth_deg))
        position = turn @ np.array([0.0, -self.distance_m, self.height_m])
        tilt = np.radians(self.tilt_deg)
        level = turn @ np.array([0.0, 1.0, 0.0])
        up = np.array([0.0, 0.0, 1.0])
        forward = np.cos(tilt) * level - np.sin(tilt) * up
        down = -(np.cos(tilt) * up + np.sin(tilt) * level)
        right = np.cross(down, forward)
        rotation = np.stack([right, down, forward])
        return _rigid(rotation, tuple(-rotation @ position))


@dataclass(frozen=True)
class Backdrop:
    """The static scene around the subject (world frame, metres, albedo in 0..1).

    ``floor``: the plane z = 0, with a faint checker of ``floor_tile_m`` tiles in colour.
    ``back_wall_m``: a vertical wall at y = ``back_wall_m`` behind the person, or ``None``
    (default: most segmentation should only need to remove the floor). Rays that hit
    nothing read 0 in depth and ``background_color`` in colour.
    """

    floor: bool = True
    floor_color: tuple[float, float, float] = (0.62, 0.56, 0.48)
    floor_tile_m: float = 0.5
    back_wall_m: float | None = None
    wall_color: tuple[float, float, float] = (0.78, 0.78, 0.74)
    background_color: tuple[float, float, float] = (0.16, 0.16, 0.18)

    def planes(self, world_to_camera: np.ndarray) -> list[tuple[np.ndarray, float, int]]:
        """The planes ``n · x = c`` in the depth-camera frame, with their surface labels."""
        world = []
        if self.floor:
            world.append((np.array([0.0, 0.0, 1.0]), 0.0, _FLOOR))
        if self.back_wall_m is not None:
            world.append((np.array([0.0, -1.0, 0.0]), -self.back_wall_m, _WALL))
        rotation, translation = world_to_camera[:3, :3], world_to_camera[:3, 3]
        return [(rotation @ n, c + float((rotation @ n) @ translation), label) for n, c, label in world]


@dataclass
class GroundTruth:
    """What frame ``index`` showed, for evaluation.

    Attributes:
        vertices: ``(V, 3)`` float64, metres, depth-camera frame.
        faces: ``(F, 3)`` int64 triangles.
        pose: the subject's pose parameters for this frame (world frame, see the subject), or ``None``.
        world_to_camera: ``(4, 4)`` world → depth-camera transform of this render.
        body: the 24-joint body pose in the **depth-camera frame** (global orientation,
            pelvis ``trans`` and ``joints`` (24, 3) all in that frame, so that
            ``BodyModel.forward(pose, trans, phenotype)`` gives the body in depth-camera
            coordinates), or ``None`` when the subject has no body pose.
    """

    vertices: np.ndarray
    faces: np.ndarray
    pose: dict | None
    world_to_camera: np.ndarray
    body: BodyPose | None = None


# ---------------------------------------------------------------------------- rendering
@dataclass
class _BackdropHits:
    """First hits of one camera's rays on the backdrop planes, per pixel ``(H, W)``.

    ``depth``: z along that camera's axis (m), ``inf`` where nothing is hit; ``surface``:
    label; ``normal``: ``(H, W, 3)`` unit plane normal (depth frame).
    """

    depth: np.ndarray
    surface: np.ndarray
    normal: np.ndarray


@dataclass
class _SubjectHits:
    """The pixels of a view's ``window`` where the subject is hit before the backdrop.

    ``mask``: ``(rows, cols)`` of the window; ``depth`` ``(M,)`` z (m) of that camera,
    ``normal`` ``(M, 3)`` interpolated unit vertex normals (depth frame, orientation as
    the mesh's), ``albedo`` ``(M, 3)`` interpolated vertex colours (when asked for).
    """

    window: tuple[slice, slice]
    mask: np.ndarray
    depth: np.ndarray
    normal: np.ndarray
    albedo: np.ndarray | None


@dataclass
class _View:
    """One camera's rays in the depth-camera frame, and what they see of the backdrop.

    ``R``, ``t``: depth frame → this camera's frame. ``origin``: camera centre (m, depth
    frame); ``directions``: ``(H, W, 3)`` float32 rays ``R^T (x/z, y/z, 1)``, whose hit
    parameter is this camera's z; ``ray_length``: their norms (distance along the ray
    per metre of z); ``valid``: pixels where the lens model is defined.
    """

    intrinsics: CameraIntrinsics
    R: np.ndarray
    t: np.ndarray
    planes: list[tuple[np.ndarray, float, int]]
    origin: np.ndarray = field(init=False)
    directions: np.ndarray = field(init=False)
    ray_length: np.ndarray = field(init=False)
    valid: np.ndarray = field(init=False)
    backdrop: _BackdropHits = field(init=False)

    def __post_init__(self) -> None:
        table = self.intrinsics.ray_table
        self.valid = np.isfinite(table).all(axis=-1)
        xy1 = np.concatenate([np.nan_to_num(table, nan=0.0), np.ones(table.shape[:2] + (1,), np.float32)], axis=-1)
        self.directions = np.ascontiguousarray(xy1 @ self.R.astype(np.float32))
        self.ray_length = np.linalg.norm(self.directions, axis=-1)
        self.origin = -self.R.T @ self.t
        self.backdrop = self._cast_planes()

    def _cast_planes(self) -> _BackdropHits:
        """Intersect every ray with the planes ``n · x = c`` (the backdrop is static)."""
        h, w = self.valid.shape
        depth = np.full((h, w), np.inf)
        surface = np.full((h, w), _NOTHING, np.int8)
        normal = np.zeros((h, w, 3))
        for n, c, label in self.planes:
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (c - n @ self.origin) / (self.directions @ n)
            closer = self.valid & (t > 0) & (t < depth)
            depth[closer], surface[closer], normal[closer] = t[closer], label, n
        return _BackdropHits(depth, surface, normal)

    def window(self, vertices: np.ndarray) -> tuple[slice, slice]:
        """Rows and columns of the image that can see the mesh (its projected bounding box).

        The whole image when any vertex projects outside it or lies behind the camera.
        """
        h, w = self.valid.shape
        uv, inside = self.intrinsics.project(vertices @ self.R.T + self.t)
        if not inside.all():
            return slice(0, h), slice(0, w)
        (u0, v0), (u1, v1) = np.floor(uv.min(axis=0)).astype(int) - 2, np.ceil(uv.max(axis=0)).astype(int) + 3
        return slice(max(v0, 0), min(v1, h)), slice(max(u0, 0), min(u1, w))

    def cast_subject(self, vertices: np.ndarray, faces: np.ndarray, vertex_normals: np.ndarray,
                     vertex_colors: np.ndarray | None = None, num_threads: int = 0,
                     appearance: SurfaceAppearance | None = None) -> _SubjectHits:
        """Raycast the subject mesh (depth frame) inside its window; keep hits before the backdrop.

        Albedo: ``appearance`` evaluated at each hit when given, else ``vertex_colors`` interpolated."""
        window = self.window(vertices)
        scene = o3d.t.geometry.RaycastingScene(nthreads=num_threads)
        scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))  # type: ignore[call-overload]  # open3d's stubs demand dtype and device
        directions = self.directions[window]
        origins = np.broadcast_to(self.origin.astype(np.float32), directions.shape)
        rays = np.ascontiguousarray(np.concatenate([origins, directions], axis=-1))
        result = scene.cast_rays(o3d.core.Tensor(rays), nthreads=num_threads)  # type: ignore[call-overload]  # open3d's stubs demand dtype and device
        t_hit = result["t_hit"].numpy()
        mask = np.isfinite(t_hit) & (t_hit < self.backdrop.depth[window]) & self.valid[window]
        corners = faces[result["primitive_ids"].numpy()[mask].astype(np.int64)]
        uv = result["primitive_uvs"].numpy()[mask]
        barycentric = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=-1)[..., None]
        normal = (vertex_normals[corners] * barycentric).sum(axis=1)
        normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
        albedo = None if vertex_colors is None else (vertex_colors[corners] * barycentric).sum(axis=1)
        if appearance is not None and vertex_colors is not None:
            albedo = appearance.albedo(corners, barycentric[..., 0])
        return _SubjectHits(window, mask, t_hit[mask].astype(np.float64), normal, albedo)


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals ``(V, 3)``."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    face_normals = np.cross(b - a, c - a)
    normals = np.stack([np.bincount(faces.ravel(), np.repeat(face_normals[:, k], 3), minlength=len(vertices))
                        for k in range(3)], axis=-1)
    return normals / np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-12)


def _lambert(albedo: np.ndarray, normal: np.ndarray, directions: np.ndarray, light: np.ndarray) -> np.ndarray:
    """Lambert shading ``(N, 3)`` in 0..1 of surfaces lit by ``light`` (unit, depth frame) and ambient light.

    Normals are turned towards the viewer first, so that a mesh's orientation does not matter.
    """
    towards_viewer = np.where(((normal * directions).sum(axis=-1) > 0)[:, None], -normal, normal)
    lambert = np.clip(towards_viewer @ light, 0.0, None)[:, None]
    return albedo * (_AMBIENT + (1.0 - _AMBIENT) * lambert)


def _to_levels(linear: np.ndarray) -> np.ndarray:
    """Colour in 0..1 → int16 8-bit levels (room for noise before clipping)."""
    return np.rint(np.clip(linear, 0.0, 1.0) * 255.0).astype(np.int16)


# A key light from the camera's side and above (direction towards the light, world frame),
# plus ambient light.
_LIGHT_DIRECTION_WORLD = np.array([-0.35, -0.8, 0.5]) / np.linalg.norm([-0.35, -0.8, 0.5])
_AMBIENT = 0.35


# ---------------------------------------------------------------------------- the source
class SyntheticSource:
    """A :class:`capture.source.FrameSource` that renders a subject into RGB-D frames.

    Frame ``i`` shows ``subject.mesh(i)`` seen from ``camera`` through ``calibration``
    (default: :func:`kinect_like_calibration`, NFOV unbinned 640×576 depth, 720p colour),
    with ``noise`` (``None``: Azure-Kinect-like defaults; ``SensorNoise.none()``: a clean
    render), at timestamps ``round(i · 10⁶ / fps)`` µs. Without a subject it renders
    ``BodySubject("turn", num_frames=num_frames, fps=fps)``: the first ``num_frames`` frames
    of the turn (90 frames: a quarter turn; a given subject's own length wins, and its
    frame rate should be ``fps``). ``seed`` drives the noise only. The noise of frame ``i`` depends only on
    ``(seed, i)``: frames can be rendered in any order and the same seed gives identical frames. ``num_threads`` is
    the raycaster's
    thread count (0: all cores). ``color_drift`` (:class:`capture.textures.ColorDrift`):
    per-frame auto-exposure and white-balance gains on the colour image (``None``: none).
    """

    def __init__(self, subject: MeshSequence | None = None, *, num_frames: int = 90, fps: int = 30, seed: int = 0,
                 noise: SensorNoise | None = None, calibration: Calibration | None = None,
                 camera: CameraPlacement | None = None, render_color: bool = True,
                 backdrop: Backdrop | None = None, num_threads: int = 0,
                 color_drift: ColorDrift | None = None) -> None:
        if fps < 1:
            raise CaptureError(f"The synthetic source needs a positive frame rate, got fps={fps}.")
        self.subject = subject if subject is not None else BodySubject("turn", num_frames=num_frames, fps=fps)
        if len(self.subject) < 1:
            raise CaptureError(f"The synthetic subject {type(self.subject).__name__} has no frames.")
        self.calibration = calibration or kinect_like_calibration()
        self.fps = fps
        self.seed = seed
        self.noise = noise or SensorNoise()
        self.camera = camera or CameraPlacement()
        self.backdrop = backdrop or Backdrop()
        self.render_color = render_color
        self.num_threads = num_threads
        self.color_drift = color_drift
        self._world_to_camera = self.camera.world_to_camera()
        self._planes = self.backdrop.planes(self._world_to_camera)
        self._light = self._world_to_camera[:3, :3] @ _LIGHT_DIRECTION_WORLD
        self._depth_view = _View(self.calibration.depth, np.eye(3), np.zeros(3), self._planes)
        self._color_view = None
        if render_color:
            self._color_view = _View(self.calibration.color, self.calibration.depth_to_color_R,
                                     self.calibration.depth_to_color_t, self._planes)
            self._backdrop_color = self._shade_backdrop(self._color_view)
        self._closed = False

    def __len__(self) -> int:
        return len(self.subject)

    def __iter__(self) -> Iterator[RGBDFrame]:
        for index in range(len(self)):
            yield self.frame(index)

    def __enter__(self) -> SyntheticSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop rendering; later calls to :meth:`frame` raise. Safe to call twice."""
        self._closed = True

    def frame(self, index: int) -> RGBDFrame:
        """Render frame ``index``: uint16 mm depth and, if enabled, uint8 RGB colour."""
        mesh, vertices = self._posed(index)
        normals = _vertex_normals(vertices, mesh.faces)
        rng = np.random.default_rng([self.seed, index])
        depth_hits = self._depth_view.cast_subject(vertices, mesh.faces, normals, num_threads=self.num_threads)
        depth = self._sense_depth(depth_hits, rng)
        color = None
        if self._color_view is not None:
            color_hits = self._color_view.cast_subject(vertices, mesh.faces, normals, mesh.vertex_colors,
                                                       self.num_threads, mesh.appearance)
            color = noisy_color(self._drifted(self._color_image(color_hits), index), self.noise, rng)
        timestamp = int(round(index * 1_000_000 / self.fps))
        return RGBDFrame(depth=depth, color=color, timestamp_us=timestamp, index=index)

    def ground_truth(self, index: int) -> GroundTruth:
        """The mesh and the body pose (depth-camera frame) that frame ``index`` shows."""
        mesh, vertices = self._posed(index)
        body = (mesh.pose or {}).get("body")
        body = body.transformed(self._world_to_camera) if isinstance(body, BodyPose) else None
        return GroundTruth(vertices, np.asarray(mesh.faces, np.int64), mesh.pose, self._world_to_camera.copy(), body)

    def _posed(self, index: int) -> tuple[SubjectMesh, np.ndarray]:
        """The subject's mesh of frame ``index`` (checked) and its vertices in the depth frame."""
        if self._closed:
            raise CaptureError("The synthetic source is closed.")
        if not 0 <= index < len(self):
            raise CaptureError(f"Synthetic frame {index} is out of range (the source has {len(self)} frames).")
        mesh = _checked_mesh(self.subject.mesh(index), type(self.subject).__name__, index)
        rotation, translation = self._world_to_camera[:3, :3], self._world_to_camera[:3, 3]
        # einsum, not BLAS: a threaded (V, 3) @ (3, 3) product stalls on a busy CPU.
        return mesh, np.einsum("ij,vj->vi", rotation, np.asarray(mesh.vertices, np.float64)) + translation

    def _sense_depth(self, hits: _SubjectHits, rng: np.random.Generator) -> np.ndarray:
        """The subject composited over the backdrop, through the sensor's noise: uint16 mm."""
        view = self._depth_view
        depth, normal = view.backdrop.depth.copy(), view.backdrop.normal.copy()
        depth[hits.window][hits.mask] = hits.depth
        normal[hits.window][hits.mask] = hits.normal
        cos_incidence = np.abs((normal * view.directions).sum(axis=-1)) / view.ray_length
        return noisy_depth_mm(depth, cos_incidence, view.ray_length, self.noise, rng)

    def _color_image(self, hits: _SubjectHits) -> np.ndarray:
        """The shaded subject pasted over the shaded backdrop: ``(H, W, 3)`` int16 levels 0..255."""
        view = self._color_view
        assert view is not None and hits.albedo is not None  # called only with a colour camera's hits
        image = self._backdrop_color.copy()
        shaded = _lambert(hits.albedo, hits.normal, view.directions[hits.window][hits.mask], self._light)
        image[hits.window][hits.mask] = _to_levels(shaded)
        return image

    def color_gains(self, index: int) -> np.ndarray:
        """(3,) the colour camera's RGB gain on frame ``index`` (ones without drift)."""
        return np.ones(3) if self.color_drift is None else self.color_drift.gains(index)

    def _drifted(self, levels: np.ndarray, index: int) -> np.ndarray:
        """Levels (H, W, 3) int16 times frame ``index``'s exposure/white-balance gains (unchanged without drift)."""
        if self.color_drift is None:
            return levels
        return np.rint(np.clip(levels * self.color_gains(index).astype(np.float32), 0, 255)).astype(np.int16)

    def _shade_backdrop(self, view: _View) -> np.ndarray:
        """The backdrop as ``view`` sees it, shaded: ``(H, W, 3)`` int16 levels (static, computed once)."""
        backdrop, hits = self.backdrop, view.backdrop
        image = np.empty(hits.normal.shape)
        image[:] = backdrop.background_color
        floor, wall = hits.surface == _FLOOR, hits.surface == _WALL
        points = view.origin + hits.depth[floor][:, None] * view.directions[floor]
        albedo = np.zeros(hits.normal.shape)
        albedo[floor] = np.asarray(backdrop.floor_color) * self._floor_checker(points)[:, None]
        albedo[wall] = backdrop.wall_color
        lit = floor | wall
        image[lit] = _lambert(albedo[lit], hits.normal[lit], view.directions[lit], self._light)
        return _to_levels(image)

    def _floor_checker(self, points: np.ndarray) -> np.ndarray:
        """Brightness factor ``(N,)`` of floor points (depth frame): a faint tile checker."""
        world = (points - self._world_to_camera[:3, 3]) @ self._world_to_camera[:3, :3]
        tiles = np.floor(world[:, :2] / self.backdrop.floor_tile_m).astype(np.int64).sum(axis=1)
        return np.where(tiles % 2 == 0, 1.0, 0.9)


def _checked_mesh(mesh: SubjectMesh, subject: str, index: int) -> SubjectMesh:
    """The subject's mesh, or a CaptureError naming what is wrong with it."""
    vertices, faces, colors = np.asarray(mesh.vertices), np.asarray(mesh.faces), np.asarray(mesh.vertex_colors)
    problem = None
    if vertices.ndim != 2 or vertices.shape[1] != 3 or not np.isfinite(vertices).all():
        problem = f"vertices must be a finite (V, 3) array, got shape {vertices.shape}"
    elif faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        problem = f"faces must be an integer (F, 3) array, got {faces.dtype} {faces.shape}"
    elif faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        problem = "faces index vertices that do not exist"
    elif colors.shape != vertices.shape:
        problem = f"vertex_colors must have the vertices' shape {vertices.shape}, got {colors.shape}"
    if problem:
        raise CaptureError(f"Frame {index} of the synthetic subject {subject} is malformed: {problem}.")
    return SubjectMesh(vertices, faces, colors, mesh.pose, mesh.appearance)


# ---------------------------------------------------------------------------- captures on disk
GROUND_TRUTH_FORMAT = 1


@dataclass
class SynthSummary:
    """What :func:`write_synthetic_capture` wrote: the recording, its ground-truth folder,
    the frame count and rate, and the recording's duration in seconds."""

    path: Path
    ground_truth: Path
    frames: int
    fps: int
    duration_s: float


@dataclass
class GroundTruthSequence:
    """A synthetic capture's ground truth as :func:`load_ground_truth` reads it.

    Everything is in the recording's **depth-camera frame** (metres), frame ``i`` of the
    ``.mkv`` matching index ``i``:

    Attributes:
        pose: ``(N, 24, 3)`` axis-angle, joint 0 the global orientation in the camera frame.
        trans: ``(N, 3)`` pelvis positions; joints: ``(N, 24, 3)`` posed joint positions.
        phenotype: ``(6,)`` Anny phenotype (``BodyModel.forward(pose[i], trans[i], phenotype)``
            is the body under the clothes, in the camera frame).
        world_to_camera: ``(4, 4)`` synthetic world (z up, floor z = 0) → depth camera.
        fps: frame rate; timestamps_us: ``(N,)`` device timestamps of the frames.
        faces: ``(F, 3)`` triangles shared by every frame (fixed topology).
        vertices: ``(N, V, 3)`` float32 watertight surface per frame (memory-mapped).
        info: subject, motion, garments and format version (``meta.json``).
        appearance: a textured capture's albedo on the surface
            (:class:`capture.textures.SurfaceAppearance`, the faces' vertex order), else ``None``.
        color_gains: ``(N, 3)`` the colour camera's per-frame RGB gains, or ``None``.
    """

    pose: np.ndarray
    trans: np.ndarray
    joints: np.ndarray
    phenotype: np.ndarray
    world_to_camera: np.ndarray
    fps: float
    timestamps_us: np.ndarray
    faces: np.ndarray
    vertices: np.ndarray
    info: dict
    appearance: SurfaceAppearance | None = None
    color_gains: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.pose)

    def body(self, index: int) -> BodyPose:
        """Frame ``index``'s body pose (depth-camera frame)."""
        return BodyPose(self.pose[index], self.trans[index], self.joints[index], self.phenotype)


def ground_truth_folder(recording: str | os.PathLike) -> Path:
    """Where a synthetic recording's ground truth lives: ``F.mkv`` → ``F_gt/``."""
    path = Path(recording)
    return path.with_name(f"{path.stem}_gt")


def write_synthetic_capture(out_mkv: str | os.PathLike, subject: str = "skirt", motion: str | Motion = "turn", *,
                            num_frames: int | None = None, fps: int = 30, seed: int = 0, noise: bool = True,
                            phenotype: dict[str, float] | None = None, resolution: int = 256,
                            progress: Callable[[int, int], None] | None = None,
                            textured: bool = False, sensor: str = "kinect",
                            scan: str | os.PathLike | None = None) -> SynthSummary:
    """Render a synthetic capture to ``out_mkv`` (Azure Kinect layout) and its ground truth.

    ``sensor``: the camera imitated (:data:`capture.sensors.SENSORS`: ``kinect``, ``femto_bolt``
    to a k4a ``.mkv``; ``d435`` to a RealSense ``.bag``; the path's suffix must match).

    ``subject``: a name of :data:`capture.subjects.SUBJECTS` (``body``, ``skirt``, ``top``,
    ``trousers``, ``outfit``); ``motion``: a shipped motion, ``"routine"`` (turning while
    moving arms and legs), a motion file or a :class:`core.motion.motion.Motion`; ``num_frames``:
    default the motion's length (looped when longer); ``noise``: Azure-Kinect-like sensor noise or a clean render;
    ``progress(frames_done, total)`` after each frame. The ground truth goes to
    :func:`ground_truth_folder` (``F_gt/``): ``poses.npz`` (``pose``, ``trans``, ``joints``,
    ``phenotype``, ``world_to_camera``, ``fps``, ``timestamps_us``; camera frame),
    ``faces.npy`` (F, 3) int32, ``vertices.npy`` (N, V, 3) float32 and ``meta.json``.
    A first run for a clothed subject builds its template (~1 min at 256, then cached).
    ``textured``: printed clothes, face and hair (:mod:`capture.textures`) and the colour
    camera's exposure/white-balance drift; the ground truth then also holds the albedo
    (``albedo.npy`` (V, 3) per vertex, the same in every frame since the prints move with the
    surface, ``albedo_coords.npy``/``albedo_regions.npy`` to evaluate it anywhere on the surface,
    ``color_gains.npy`` (N, 3) the drift of each frame). Shape and depth are the same either way.
    ``scan``: a scanned body of another model (:class:`capture.scan_subject.ScanSubject`'s ``.obj``)
    plays the motion instead of Anny (``subject`` ``body``: no garments, no texture).
    """
    from capture.recording import record

    out = Path(out_mkv)
    if not out.parent.is_dir():
        raise CaptureError(f"Cannot write {out}: the folder {out.parent} does not exist.")
    model = sensor_model(sensor)
    if out.suffix.lower() != model.suffix:
        raise CaptureError(f"A synthetic {model.title} capture is written as a {model.suffix}; "
                           f"name it {out.stem}{model.suffix} instead of {out.name}.")
    body = (_scan_subject(scan, motion, subject, num_frames, fps, textured) if scan is not None else
            BodySubject(motion, phenotype, garments_for(subject), num_frames, fps, seed, resolution, textured))
    drift = ColorDrift(seed, fps) if textured else None
    if sensor == "kinect":  # exactly the renderer's defaults, so Kinect captures stay bit-identical
        source = SyntheticSource(body, fps=fps, seed=seed, noise=None if noise else SensorNoise.none(),
                                 color_drift=drift)
    else:
        sensor_noise = model.noise()
        clean = replace(SensorNoise.none(), min_range_m=sensor_noise.min_range_m, max_range_m=sensor_noise.max_range_m)
        source = SyntheticSource(body, fps=fps, seed=seed, noise=sensor_noise if noise else clean,
                                 calibration=model.calibration(), color_drift=drift)
    writer = _GroundTruthWriter(ground_truth_folder(out), source, subject, motion)
    if sensor != "kinect":
        writer.meta["sensor"] = sensor
    total = len(source)

    def on_frame(frame: RGBDFrame, written: int) -> None:
        writer.add(frame)
        if progress is not None:
            progress(written, total)

    with source:
        summary = record(source, out, on_frame=on_frame)
    writer.close()
    return SynthSummary(out, writer.folder, summary.frames, fps, summary.duration_s)


def _scan_subject(scan: str | os.PathLike, motion: str | Motion, subject: str, num_frames: int | None, fps: int,
                  textured: bool):
    """The scanned body of :func:`write_synthetic_capture` (no garments or prints to put on it)."""
    from capture.scan_subject import ScanSubject

    if subject != "body" or textured:
        raise CaptureError(f"A scanned body is rendered as it is: subject 'body' without texture, not {subject!r}"
                           f"{' textured' if textured else ''}.")
    return ScanSubject(Path(scan), motion=motion, num_frames=num_frames, fps=fps)


class _GroundTruthWriter:
    """Streams each recorded frame's ground truth into a ``F_gt/`` folder (see :func:`write_synthetic_capture`)."""

    def __init__(self, folder: Path, source: SyntheticSource, subject: str, motion: str | Motion) -> None:
        self.folder, self.source = folder, source
        folder.mkdir(parents=True, exist_ok=True)
        first = source.ground_truth(0)
        count = len(source)
        np.save(folder / "faces.npy", first.faces.astype(np.int32))
        self.vertices_path = folder / "vertices.npy"
        self.shape = (count, len(first.vertices), 3)
        np.lib.format.open_memmap(self.vertices_path, mode="w+", dtype=np.float32, shape=self.shape).flush()
        self.pose, self.trans, self.joints = np.zeros((count, 24, 3)), np.zeros((count, 3)), np.zeros((count, 24, 3))
        self.timestamps = np.zeros(count, np.int64)
        assert first.body is not None  # a BodySubject's ground truth always holds the body
        self.phenotype = first.body.phenotype
        self.world_to_camera = first.world_to_camera
        self.meta = {"format": GROUND_TRUTH_FORMAT, "subject": subject,
                     "motion": motion if isinstance(motion, str) else motion.name,
                     "garments": [g.kind for g in getattr(source.subject, "garments", ())],
                     "frame": "depth camera (metres, x right, y down, z forward)"}
        self.written = 0
        appearance = getattr(source.subject, "appearance", None)
        if appearance is not None:
            np.save(folder / "albedo.npy", appearance.vertex_albedo().astype(np.float32))
            np.save(folder / "albedo_coords.npy", appearance.coords.astype(np.float64))
            np.save(folder / "albedo_regions.npy", appearance.regions)
            np.save(folder / "color_gains.npy", np.stack([source.color_gains(i) for i in range(count)]))
            self.meta["texture"] = {"layout": appearance.layout.as_dict()}

    def add(self, frame: RGBDFrame) -> None:
        truth = self.source.ground_truth(frame.index)
        # Mapped for this frame only: one mapping held open keeps every frame written so far
        # resident in this process (a 3-minute clothed capture: ~4 GB).
        np.load(self.vertices_path, mmap_mode="r+")[frame.index] = truth.vertices
        body = truth.body
        assert body is not None
        self.pose[frame.index], self.trans[frame.index], self.joints[frame.index] = body.pose, body.trans, body.joints
        self.timestamps[frame.index] = frame.timestamp_us
        self.written = max(self.written, frame.index + 1)

    def close(self) -> None:
        """Trim the vertices and write the poses and metadata (only the frames recorded)."""
        count = self.written
        if count < self.shape[0]:
            np.save(self.vertices_path, np.array(np.load(self.vertices_path, mmap_mode="r")[:count]))
        np.savez(self.folder / "poses.npz", pose=self.pose[:count], trans=self.trans[:count],
                 joints=self.joints[:count], phenotype=self.phenotype,
                 world_to_camera=self.world_to_camera, fps=float(self.source.fps),
                 timestamps_us=self.timestamps[:count])
        (self.folder / "meta.json").write_text(json.dumps(self.meta, indent=2))


def load_ground_truth(folder: str | os.PathLike) -> GroundTruthSequence:
    """Read a ground-truth folder written by :func:`write_synthetic_capture` (``F_gt/`` or ``F.mkv``)."""
    folder = Path(folder)
    if folder.suffix.lower() in (".mkv", ".bag"):
        folder = ground_truth_folder(folder)
    needed = [folder / name for name in ("poses.npz", "faces.npy", "vertices.npy", "meta.json")]
    missing = [path.name for path in needed if not path.is_file()]
    if missing:
        raise CaptureError(f"{folder} is not a synthetic ground-truth folder: {', '.join(missing)} missing.")
    with np.load(needed[0]) as poses:
        arrays = {key: poses[key] for key in poses.files}
    vertices = np.load(needed[2], mmap_mode="r")
    if vertices.ndim != 3 or len(vertices) != len(arrays["pose"]):
        raise CaptureError(f"{needed[2]} holds {vertices.shape} vertices for {len(arrays['pose'])} poses; "
                           "the folder is incomplete, write it again.")
    info = json.loads(needed[3].read_text())
    appearance, gains = None, None
    if "texture" in info and (folder / "albedo_coords.npy").is_file():
        from capture.textures import FaceLayout

        appearance = SurfaceAppearance(np.load(folder / "albedo_coords.npy"), np.load(folder / "albedo_regions.npy"),
                                       FaceLayout.from_dict(info["texture"]["layout"]))
        gains = np.load(folder / "color_gains.npy")
    return GroundTruthSequence(arrays["pose"], arrays["trans"], arrays["joints"], arrays["phenotype"],
                               arrays["world_to_camera"], float(arrays["fps"]), arrays["timestamps_us"],
                               np.load(needed[1]), vertices, info, appearance, gains)
