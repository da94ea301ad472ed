"""What the tracker fits a frame to: the person's points, silhouette, camera and 2-D keypoints
(camera frame, metres)."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import torch

from core.body import skeleton
from core.body.skeleton import JOINT_INDEX, NUM_JOINTS
from core.tracking.options import CAMERA_UP, HIDDEN_SOLE_M, PoseFitOptions
from core.tracking.pointcloud import Plane, PointCloud


@dataclasses.dataclass(frozen=True)
class KeypointRays:
    """The colour camera's rays through a frame's sure 2-D keypoints, in the depth-camera frame:
    ``origin`` (3,) metres, the colour camera's centre; ``directions`` (24, 3) unit vectors in
    :mod:`core.body.skeleton` joint order, NaN where the detector gave no sure keypoint. Unlike the
    lifted keypoints they need no person points at the pixel (a forearm the segmentation cut off)."""

    origin: np.ndarray
    directions: np.ndarray

    def angles(self, joints: np.ndarray) -> np.ndarray:
        """(24,) radians between each ray and the direction to its joint (``joints`` (24, 3), depth-camera
        frame; NaN where no ray): the 2-D keypoint's image distance, as seen from the colour camera."""
        towards = joints - self.origin
        cross = np.linalg.norm(np.cross(towards, self.directions), axis=1)
        return np.arctan2(cross, (towards * self.directions).sum(1))

    def swapped(self, mirror: list[int]) -> KeypointRays:
        """The rays with each joint's taken from joint ``mirror[joint]`` (left and right exchanged)."""
        return KeypointRays(self.origin, self.directions[mirror])


@dataclasses.dataclass
class Observation:
    """One frame's person points, prepared for the fit (torch, on the fit's device).

    Attributes:
        points: (N, 3) metres, depth-camera frame (a random subsample of the cloud).
        normals: (N, 3) unit normals facing the camera.
        silhouette: (H, W) bool, the person's depth pixels dilated by a margin.
        pinhole: (4,) ``fx, fy, cx, cy`` of a distortion-free camera fitted to the cloud's
            points and pixels (enough to test body points against the silhouette).
        point_count: points in the whole cloud.
        stature_m: the person's height estimate (metres): the highest point above the floor, or
            without a floor the cloud's extent along the camera's −y plus ``HIDDEN_SOLE_M``.
        keypoints: (24, 3) metres, NaN where unknown, or None.
        cloud_points, cloud_normals: (P, 3) float32 numpy, the whole cloud (all its points), for
            the projective terms of :class:`GaussNewtonTracker`.
        pixel_index: (H, W) int32 numpy, the ``cloud_points`` row seen at each depth pixel
            (−1 where none); same size as ``silhouette``.
        scene_depth: (H, W) float32 numpy, the whole depth image (metres, 0 = no return), or
            None: beside the silhouette a body point is in free space only where the camera
            saw the scene behind it (or nothing), not where something else stands at or in front
            of its depth (e.g. a forearm the person segmentation cut off as a separate object).
        keypoint_rays: the colour camera's rays through the sure 2-D keypoints, or None; they judge
            between the two passes' arms (:func:`core.tracking.offline.combine_passes`).
    """

    points: torch.Tensor
    normals: torch.Tensor
    silhouette: torch.Tensor
    pinhole: torch.Tensor
    point_count: int
    stature_m: float
    keypoints: torch.Tensor | None = None
    cloud_points: np.ndarray | None = None
    cloud_normals: np.ndarray | None = None
    pixel_index: np.ndarray | None = None
    scene_depth: np.ndarray | None = None
    floor: Plane | None = None
    keypoint_rays: KeypointRays | None = None

    @property
    def up(self) -> np.ndarray:
        """(3,) unit up direction in the camera frame: the floor's normal, else ``CAMERA_UP``."""
        return CAMERA_UP if self.floor is None else np.asarray(self.floor.normal, np.float64)


def make_observation(cloud: PointCloud, options: PoseFitOptions, device: torch.device | str = "cpu",
                     image_size: tuple[int, int] | None = None, keypoints: np.ndarray | None = None,
                     rng: np.random.Generator | None = None, depth_mm: np.ndarray | None = None,
                     floor: Plane | None = None, keypoint_rays: KeypointRays | None = None) -> Observation | None:
    """The fit's view of a person cloud, or None when it has fewer than ``options.min_points``.

    ``image_size`` ``(width, height)`` of the depth image bounds the silhouette (body points
    beyond it are outside the view); without it the cloud's pixel extent plus a margin is used.
    ``depth_mm`` (H, W) uint16, the frame's whole depth image (millimetres), refines the
    silhouette test (see :attr:`Observation.scene_depth`); its size must be ``image_size``.
    ``floor``: the floor plane the segmentation found (gravity prior, contact, stature).
    ``keypoint_rays``: see :attr:`Observation.keypoint_rays`.
    """
    finite = np.isfinite(cloud.points).all(1)
    if cloud.normals is not None:
        finite &= np.isfinite(cloud.normals).all(1)
    cloud = cloud.select(finite)
    if len(cloud) < max(options.min_points, 8) or cloud.normals is None:
        return None
    rng = rng or np.random.default_rng(options.seed)
    pick = rng.choice(len(cloud), options.observed_points, replace=len(cloud) < options.observed_points)
    as_tensor = lambda array: torch.as_tensor(np.asarray(array, np.float32), device=device)  # noqa: E731
    silhouette = _silhouette(cloud.pixels, image_size, options.silhouette_margin_px)
    pixel_index = np.full(silhouette.shape, -1, np.int32)
    inside = (cloud.pixels[:, 0] < silhouette.shape[1]) & (cloud.pixels[:, 1] < silhouette.shape[0])
    pixel_index[cloud.pixels[inside, 1], cloud.pixels[inside, 0]] = np.flatnonzero(inside)
    return Observation(
        points=as_tensor(cloud.points[pick]), normals=as_tensor(cloud.normals[pick]),
        silhouette=torch.as_tensor(silhouette, device=device),
        pinhole=as_tensor(_fit_pinhole(cloud.points, cloud.pixels)), point_count=len(cloud),
        stature_m=_stature_m(cloud.points, floor),
        keypoints=None if keypoints is None else as_tensor(keypoints),
        cloud_points=np.asarray(cloud.points, np.float32), cloud_normals=np.asarray(cloud.normals, np.float32),
        pixel_index=pixel_index,
        scene_depth=None if depth_mm is None else np.asarray(depth_mm, np.float32) / 1000.0, floor=floor,
        keypoint_rays=keypoint_rays,
    )


def _stature_m(points: np.ndarray, floor: Plane | None) -> float:
    """Standing height (metres) of a person seen as (N, 3) points: the highest point above the
    floor, or without one the extent along −y plus the soles the segmentation removed."""
    if floor is None:
        return float(np.ptp(points[:, 1])) + HIDDEN_SOLE_M
    return float(floor.signed_distance(points.astype(np.float64)).max())


def _silhouette(pixels: np.ndarray, image_size: tuple[int, int] | None, margin: int) -> np.ndarray:
    """(H, W) bool mask of the given ``(u, v)`` pixels, dilated by ``margin`` pixels."""
    if image_size is None:
        width, height = int(pixels[:, 0].max()) + 2 * margin + 2, int(pixels[:, 1].max()) + 2 * margin + 2
    else:
        width, height = image_size
    mask = np.zeros((height, width), np.uint8)
    mask[pixels[:, 1], pixels[:, 0]] = 1
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin + 1, 2 * margin + 1))
    return cv2.dilate(mask, kernel).astype(bool)


def _fit_pinhole(points: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """``fx, fy, cx, cy`` by least squares from ``u = fx x/z + cx``, ``v = fy y/z + cy``."""
    x = points[:, 0] / points[:, 2]
    y = points[:, 1] / points[:, 2]
    ones = np.ones_like(x)
    (fx, cx), *_ = np.linalg.lstsq(np.stack([x, ones], 1), pixels[:, 0].astype(np.float64), rcond=None)
    (fy, cy), *_ = np.linalg.lstsq(np.stack([y, ones], 1), pixels[:, 1].astype(np.float64), rcond=None)
    return np.array([fx, fy, cx, cy])


_KEYPOINT_DEPTH_BAND_M = 0.08  # how far behind its lifted keypoint a joint may lie (a wrist behind the hand)
_FITTED_KEYPOINTS = np.isin(np.arange(NUM_JOINTS), [JOINT_INDEX[f"{side}_{part}"] for side in ("left", "right")
                                                    for part in ("elbow", "wrist")])
"""(24,) bool: the keypoints that find and pull arms, the forearms' (depth alone tracks the rest well)."""
_SIDE_KEYPOINTS = np.isin(np.arange(NUM_JOINTS), [JOINT_INDEX[f"{side}_{part}"] for side in ("left", "right")
                                                  for part in ("shoulder", "hip")])
"""(24,) bool: the keypoints that only tell left from right (:func:`sided_keypoints`)."""
_MIRRORED_JOINTS = [JOINT_INDEX[name.replace("left", "right") if "left" in name else name.replace("right", "left")]
                    for name in skeleton.JOINT_NAMES]
_SIDE_SWAP_MARGIN_M = 0.1  # a swap must bring the side keypoints this much nearer in all
def keypoints_of(observation: Observation) -> np.ndarray:
    """(24, 3) float64 numpy keypoints of an observation that the fit uses (:data:`_FITTED_KEYPOINTS`;
    metres, NaN where unknown)."""
    assert observation.keypoints is not None  # callers check first
    keypoints = observation.keypoints.detach().cpu().double().numpy().copy()
    keypoints[~_FITTED_KEYPOINTS] = np.nan
    return keypoints


def sided_keypoints(observation: Observation, joints: np.ndarray) -> Observation:
    """The observation with its keypoints' left and right swapped where that puts their shoulders
    and hips (:data:`_SIDE_KEYPOINTS`) clearly nearer the tracked ``joints`` (24, 3): seen from
    behind or side-on, a 2-D detector mistakes one side for the other. Otherwise unchanged."""
    if observation.keypoints is None:
        return observation
    keypoints = observation.keypoints.detach().cpu().double().numpy()
    swapped = keypoints[_MIRRORED_JOINTS]
    same = np.nansum(keypoint_distances(joints, keypoints)[_SIDE_KEYPOINTS])
    crossed = np.nansum(keypoint_distances(joints, swapped)[_SIDE_KEYPOINTS])
    if crossed < 0.5 * same and same - crossed > _SIDE_SWAP_MARGIN_M:
        rays = observation.keypoint_rays
        return dataclasses.replace(observation, keypoints=torch.as_tensor(swapped).to(observation.keypoints),
                                   keypoint_rays=None if rays is None else rays.swapped(_MIRRORED_JOINTS))
    return observation


def keypoint_distances(joints: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
    """(24,) metres from posed joints (24, 3) to their keypoints (24, 3, depth-camera frame; NaN
    where none is known): the offset across the camera ray, and along it the part in front of the
    keypoint or more than ``_KEYPOINT_DEPTH_BAND_M`` behind it."""
    ray = keypoints / np.linalg.norm(keypoints, axis=1, keepdims=True)
    offset = joints - keypoints
    along = (offset * ray).sum(1, keepdims=True)
    beyond = np.minimum(along, 0.0) + np.maximum(along - _KEYPOINT_DEPTH_BAND_M, 0.0)
    return np.linalg.norm(np.concatenate([offset - along * ray, beyond], 1), axis=1)


def upright_facing_camera(up: np.ndarray) -> np.ndarray:
    """(3, 3) rotation canonical (y up, facing +z, left +x) → camera frame of a person standing
    along ``up`` (3,) (unit, camera frame) and facing the camera: their front is the camera's −z
    made perpendicular to ``up``, their left ``up × front`` (the image's right when upright)."""
    front = np.array([0.0, 0.0, -1.0]) + up[2] * up
    front /= np.linalg.norm(front)
    return np.stack([np.cross(up, front), up, front], axis=1)


def initial_guesses(observation: Observation, headings: tuple[float, ...],
                    arm_drops: tuple[float, ...]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Starting roots (C, 3, 3), local poses (C, 23, 3) and trans (C, 3) for a first frame:
    upright (along :attr:`Observation.up`), turned by each heading (radians about the body's up
    axis; 0 faces the camera), arms lowered from the T-pose by each arm drop; the pelvis a
    little behind the points' centroid (the camera sees the body's front)."""
    device, dtype = observation.points.device, observation.points.dtype
    centroid = observation.points.mean(0)
    pelvis = centroid + torch.tensor([0.0, 0.0, 0.08], device=device, dtype=dtype)
    upright = torch.as_tensor(upright_facing_camera(observation.up), dtype=dtype)
    roots, poses = [], []
    for heading in headings:
        turn = skeleton.axis_angle_to_matrix(torch.tensor([0.0, heading, 0.0], dtype=dtype))
        for drop in arm_drops:
            pose = torch.zeros(NUM_JOINTS - 1, 3, dtype=dtype)
            pose[JOINT_INDEX["left_shoulder"] - 1, 2] = -drop
            pose[JOINT_INDEX["right_shoulder"] - 1, 2] = drop
            roots.append(upright @ turn)
            poses.append(pose)
    count = len(roots)
    return (torch.stack(roots).to(device), torch.stack(poses).to(device), pelvis.expand(count, 3).clone())
