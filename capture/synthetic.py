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

Subjects are pluggable through :class:`MeshSequence`; the default, :class:`AnnyTurnSubject`,
is the capture routine: an Anny body facing the camera in an A-pose that turns once about
the vertical axis while moving its arms a little.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Iterator, Protocol

import numpy as np
import open3d as o3d

from capture.calibration import Calibration, CameraIntrinsics, kinect_like_calibration
from capture.frames import CaptureError, RGBDFrame
from capture.synthetic_noise import SensorNoise, noisy_color, noisy_depth_mm

if TYPE_CHECKING:
    import anny

__all__ = ["AnnyTurnSubject", "Backdrop", "CameraPlacement", "GroundTruth", "MeshSequence", "SensorNoise",
           "SubjectMesh", "SyntheticSource"]

# Labels of what a pixel's ray hits of the backdrop.
_NOTHING, _FLOOR, _WALL = 0, 1, 2


# ---------------------------------------------------------------------------- subjects
@dataclass
class SubjectMesh:
    """One frame of a subject, in the world frame.

    Attributes:
        vertices: ``(V, 3)`` float, metres, world frame (z up, floor z = 0).
        faces: ``(F, 3)`` int vertex indices of triangles.
        vertex_colors: ``(V, 3)`` float albedo in 0..1.
        pose: the pose parameters that produced this mesh (any dict), or ``None``.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray
    pose: dict | None = None


class MeshSequence(Protocol):
    """A subject to render: a fixed number of meshes, one per frame."""

    def __len__(self) -> int: ...

    def mesh(self, index: int) -> SubjectMesh: ...


@functools.lru_cache(maxsize=1)
def _anny_model() -> anny.Anny:
    """Anny's default model (104-bone rig, 13,718 vertices), built once per process.

    The first build on a machine takes ~90 s (Anny assembles its model data and caches
    ~800 MB in ``~/.cache/anny``, overridable with ``ANNY_CACHE_DIR``; Warp compiles its
    skinning kernel into ``~/.cache/warp``); afterwards a build takes ~0.5 s.
    """
    import warp

    if warp.config.log_level <= warp.LOG_INFO:
        warp.config.log_level = warp.LOG_WARNING  # not Warp's device banner on stdout in every run
    import anny

    return anny.Anny()


# Albedo per body region, from the bone that dominates each vertex's skinning weights:
# a T-shirt, jeans, shoes, skin elsewhere, so the person reads as a person in colour.
_SKIN = (0.86, 0.66, 0.53)
_REGION_COLORS: tuple[tuple[tuple[str, ...], tuple[float, float, float]], ...] = (
    (("spine", "clavicle", "shoulder01", "upperarm01"), (0.72, 0.22, 0.20)),
    (("root", "pelvis", "upperleg", "lowerleg"), (0.18, 0.26, 0.45)),
    (("foot", "toe"), (0.12, 0.12, 0.14)),
    (("eye",), (0.08, 0.08, 0.08)),
)


class AnnyTurnSubject:
    """The capture routine on an Anny body: face the camera in an A-pose, turn 360°.

    Over ``num_frames`` frames the body turns ``turns`` times about the vertical axis
    (counter-clockwise seen from above, starting facing −y, i.e. the default camera) and
    swings its arms a little: abduction by up to ``arm_swing_deg`` about the A-pose of
    Anny's rest pose (arms ~45° below horizontal) and a smaller forward swing. Frame 0
    is the rest A-pose. ``seed`` varies the arm motion's amplitudes and rates.
    Posed with Anny's own bone rotations ('local-ref' deltas: world-aligned rotations
    about each bone's head) and the root's rigid transform; the feet rest on z = 0.
    """

    def __init__(self, num_frames: int = 90, phenotype: dict[str, float] | None = None, seed: int = 0,
                 turns: float = 1.0, arm_swing_deg: float = 12.0) -> None:
        if num_frames < 1:
            raise CaptureError(f"A synthetic subject needs at least one frame, got num_frames={num_frames}.")
        self._model = _anny_model()
        self._phenotype = self._checked_phenotype(phenotype or {})
        self._num_frames = num_frames
        self._turns = turns
        rng = np.random.default_rng(seed)
        self._abduction_deg = arm_swing_deg * rng.uniform(0.7, 1.3)
        self._flexion_deg = 0.5 * arm_swing_deg * rng.uniform(0.7, 1.3)
        self._arm_cycles = rng.uniform(1.5, 2.5)
        self._faces = self._model.get_triangular_faces().numpy().astype(np.int64)
        self._colors = self._region_colors()
        self._rest = self._rest_model()
        self._floor_offset = float(self._run_model({})[:, 2].min())

    def __len__(self) -> int:
        return self._num_frames

    @property
    def model(self) -> anny.Anny:
        """The Anny model that poses the body (one per process, shared by every subject)."""
        return self._model

    def _checked_phenotype(self, phenotype: dict[str, float]) -> dict[str, float]:
        labels = list(self._model.phenotype_labels)
        for key, value in phenotype.items():
            if key not in labels:
                raise CaptureError(f"Unknown Anny phenotype {key!r}; use one of {', '.join(labels)}.")
            if not 0.0 <= float(value) <= 1.0:
                raise CaptureError(f"Anny phenotype {key!r} must lie in 0..1, got {value}.")
        return {key: float(value) for key, value in phenotype.items()}

    def _region_colors(self) -> np.ndarray:
        """``(V, 3)`` albedo from each vertex's dominant bone."""
        weights = self._model.vertex_bone_weights.numpy()
        bones = self._model.vertex_bone_indices.numpy()[np.arange(len(weights)), weights.argmax(axis=1)]
        colors = np.tile(np.asarray(_SKIN), (len(weights), 1))
        labels = np.asarray(self._model.bone_labels)[bones]
        for prefixes, color in _REGION_COLORS:
            colors[np.any([np.char.startswith(labels, prefix) for prefix in prefixes], axis=0)] = color
        return colors

    def _rest_model(self) -> dict:
        """Anny's rest vertices and bone poses for the phenotype (fixed for the subject)."""
        import torch

        with torch.no_grad():
            return self._model(phenotype_kwargs=self._phenotype or None)

    def _run_model(self, deltas: dict[str, np.ndarray]) -> np.ndarray:
        """Anny's posed vertices ``(V, 3)`` (m, world) for per-bone 4×4 deltas.

        The second half of Anny's ``forward`` (kinematics and skinning) on the cached rest
        model: the phenotype's blendshapes are evaluated once per subject, not per frame.
        """
        import torch

        pose = {bone: torch.as_tensor(matrix, dtype=self._model.dtype)[None] for bone, matrix in deltas.items()}
        with torch.no_grad():
            transforms, _ = self._model.get_bone_transforms(pose or None, self._rest["rest_bone_poses"])
            vertices = self._model.get_skinned_vertices(self._rest["rest_vertices"], transforms)
        return vertices[0].numpy()

    def pose(self, index: int) -> dict:
        """The pose of frame ``index``: Anny 'local-ref' bone deltas (4×4, m) and the turn."""
        phase = index / self._num_frames
        yaw = 2.0 * np.pi * self._turns * phase
        swing = np.sin(2.0 * np.pi * self._arm_cycles * phase)
        abduction = np.radians(self._abduction_deg) * swing
        flexion = np.radians(self._flexion_deg) * np.sin(2.0 * np.pi * 1.5 * self._arm_cycles * phase)
        root = _rigid(_rotation_z(yaw), (0.0, 0.0, -self._floor_offset))
        # About +y, a positive angle lowers the left arm (+x side), a negative one the right.
        left = _rigid(_rotation_x(flexion) @ _rotation_y(abduction))
        right = _rigid(_rotation_x(flexion) @ _rotation_y(-abduction))
        return {
            "model": "anny", "parameterization": "local-ref", "yaw_rad": float(yaw),
            "phenotype": dict(self._phenotype),
            "bone_deltas": {"root": root, "upperarm01.L": left, "upperarm01.R": right},
        }

    def mesh(self, index: int) -> SubjectMesh:
        """Frame ``index``'s posed body in the world frame, with its pose."""
        if not 0 <= index < self._num_frames:
            raise CaptureError(f"Subject frame {index} is out of range (the subject has {self._num_frames} frames).")
        pose = self.pose(index)
        return SubjectMesh(self._run_model(pose["bone_deltas"]), self._faces, self._colors, pose)


def _rotation_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _rotation_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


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
        pose: the subject's pose parameters for this frame (see the subject), or ``None``.
        world_to_camera: ``(4, 4)`` world → depth-camera transform of this render.
    """

    vertices: np.ndarray
    faces: np.ndarray
    pose: dict | None
    world_to_camera: np.ndarray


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
                     vertex_colors: np.ndarray | None = None, num_threads: int = 0) -> _SubjectHits:
        """Raycast the subject mesh (depth frame) inside its window; keep hits before the backdrop."""
        window = self.window(vertices)
        scene = o3d.t.geometry.RaycastingScene(nthreads=num_threads)
        scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
        directions = self.directions[window]
        origins = np.broadcast_to(self.origin.astype(np.float32), directions.shape)
        rays = np.ascontiguousarray(np.concatenate([origins, directions], axis=-1))
        result = scene.cast_rays(o3d.core.Tensor(rays), nthreads=num_threads)
        t_hit = result["t_hit"].numpy()
        mask = np.isfinite(t_hit) & (t_hit < self.backdrop.depth[window]) & self.valid[window]
        corners = faces[result["primitive_ids"].numpy()[mask].astype(np.int64)]
        uv = result["primitive_uvs"].numpy()[mask]
        barycentric = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=-1)[..., None]
        normal = (vertex_normals[corners] * barycentric).sum(axis=1)
        normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
        albedo = None if vertex_colors is None else (vertex_colors[corners] * barycentric).sum(axis=1)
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
    render), at timestamps ``round(i · 10⁶ / fps)`` µs. Without a subject it renders an
    :class:`AnnyTurnSubject` of ``num_frames`` frames (a given subject's own length wins;
    the default subject's motion does not depend on ``seed``, which drives the noise). The noise of frame ``i`` depends only on ``(seed, i)``: frames can be rendered in any
    order and the same seed gives identical frames. ``num_threads`` is the raycaster's
    thread count (0: all cores).
    """

    def __init__(self, subject: MeshSequence | None = None, *, num_frames: int = 90, fps: int = 30, seed: int = 0,
                 noise: SensorNoise | None = None, calibration: Calibration | None = None,
                 camera: CameraPlacement | None = None, render_color: bool = True,
                 backdrop: Backdrop | None = None, num_threads: int = 0) -> None:
        if fps < 1:
            raise CaptureError(f"The synthetic source needs a positive frame rate, got fps={fps}.")
        self.subject = subject if subject is not None else AnnyTurnSubject(num_frames)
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
                                                       self.num_threads)
            color = noisy_color(self._color_image(color_hits), self.noise, rng)
        timestamp = int(round(index * 1_000_000 / self.fps))
        return RGBDFrame(depth=depth, color=color, timestamp_us=timestamp, index=index)

    def ground_truth(self, index: int) -> GroundTruth:
        """The mesh (depth-camera frame) and pose that frame ``index`` shows."""
        mesh, vertices = self._posed(index)
        return GroundTruth(vertices, np.asarray(mesh.faces, np.int64), mesh.pose, self._world_to_camera.copy())

    def _posed(self, index: int) -> tuple[SubjectMesh, np.ndarray]:
        """The subject's mesh of frame ``index`` (checked) and its vertices in the depth frame."""
        if self._closed:
            raise CaptureError("The synthetic source is closed.")
        if not 0 <= index < len(self):
            raise CaptureError(f"Synthetic frame {index} is out of range (the source has {len(self)} frames).")
        mesh = _checked_mesh(self.subject.mesh(index), type(self.subject).__name__, index)
        rotation, translation = self._world_to_camera[:3, :3], self._world_to_camera[:3, 3]
        return mesh, np.asarray(mesh.vertices, np.float64) @ rotation.T + translation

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
        image = self._backdrop_color.copy()
        shaded = _lambert(hits.albedo, hits.normal, view.directions[hits.window][hits.mask], self._light)
        image[hits.window][hits.mask] = _to_levels(shaded)
        return image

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
    return SubjectMesh(vertices, faces, colors, mesh.pose)
