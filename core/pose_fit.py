"""Fitting the body model to one person's depth points: root, 24-joint pose and shape.

The optimiser behind :mod:`core.pose_init`. Everything here is in the **depth-camera
frame** (metres, x right, y down, z forward, camera at the origin). Shape letters: B frames
fitted together, N observed points per frame, M body points (a fixed subset of the body's
vertices), J joints (24).

A fitted pose follows :mod:`core.body`: ``pose`` (B, 24, 3) axis-angle whose joint 0 is
the global orientation and ``trans`` (B, 3) the pelvis position, both in the depth-camera
frame, so that ``BodyModel.forward(pose, trans, phenotype)`` puts the body where the camera
saw it.

Energy per frame (:meth:`PoseFitter.energy`), minimised with Adam, correspondences
refreshed every few steps by KD-tree (ICP style):

* observed → body: each observed point to the tangent plane of its nearest body point
  (plus a little of the tangential offset), Geman–McClure robust, so that loose clothing
  and sensor outliers cannot drag the body;
* body → observed: each body point that faces the camera and projects inside the person's
  silhouette to its nearest observed point, robust likewise (partial views: the back of the
  body and anything outside the image ask for nothing);
* pose prior: weighted L2 towards zero for joints the depth barely sees (spine, neck,
  collars, wrists, hands, feet) and a hinge beyond per-joint angle bounds;
* temporal smoothness to the previous frame (the one before a batch is held fixed);
* optional 3-D keypoints (e.g. a 2-D detector lifted by depth), robust, where given.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import torch
from scipy.spatial import cKDTree

from core import skeleton
from core.body import BodyModel
from core.pointcloud import PointCloud
from core.skeleton import JOINT_INDEX, NUM_JOINTS

# Canonical (y up, facing +z, left +x) → depth camera, for a person upright and facing the
# camera: up is −y, facing the camera is −z, their left is the image's right (+x).
FACING_CAMERA = torch.tensor([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
A_POSE_ARM_DROP = 0.8  # radians below the T-pose: the A-pose the capture routine asks for
HIDDEN_SOLE_M = 0.03  # person segmentation removes the bottom of the feet with the floor (metres)

# Per-joint L2 weights of the pose prior (towards the T-pose zero) and angle bounds (radians).
_PRIOR_WEIGHTS = {
    "spine1": 4.0, "spine2": 4.0, "spine3": 4.0, "neck": 4.0, "head": 2.0,
    "left_collar": 8.0, "right_collar": 8.0, "left_wrist": 4.0, "right_wrist": 4.0,
    "left_hand": 8.0, "right_hand": 8.0, "left_foot": 8.0, "right_foot": 8.0,
    "left_ankle": 2.0, "right_ankle": 2.0,
}
_DEFAULT_PRIOR_WEIGHT = 0.05
_ANGLE_BOUNDS = {
    "spine1": 0.6, "spine2": 0.5, "spine3": 0.5, "neck": 0.6, "head": 0.7,
    "left_collar": 0.3, "right_collar": 0.3, "left_wrist": 1.0, "right_wrist": 1.0,
    "left_hand": 0.3, "right_hand": 0.3, "left_foot": 0.4, "right_foot": 0.4,
    "left_ankle": 0.7, "right_ankle": 0.7, "left_knee": 2.4, "right_knee": 2.4,
    "left_elbow": 2.6, "right_elbow": 2.6,
}
_DEFAULT_ANGLE_BOUND = math.pi


@dataclasses.dataclass
class PoseFitOptions:
    """Sizes, step counts and weights of the fit (defaults: the benchmark's settings).

    Attributes:
        observed_points: observed points per frame used by the fit (random subsample).
        body_points: body vertices used by the fit (fixed, area-weighted subset).
        first_iterations: Adam steps fitting the first frame's root and pose.
        shape_iterations: Adam steps then fitting the phenotype jointly with that pose.
        track_iterations: Adam steps per batch of later frames.
        correspondence_every: steps between nearest-neighbour refreshes.
        batch_frames: frames fitted together (sharing the smoothness term).
        robust_scale_m: Geman–McClure scale σ (metres) of the data terms.
        tangential_weight: share of the tangential offset in a point's distance.
        learning_rate: Adam step for rotations (radians) and translations (metres).
        body_to_points_weight, prior_weight, smooth_weight, keypoint_weight: term weights.
        smooth_scale_rad, smooth_scale_m: expected frame-to-frame change (30 fps).
        min_points: frames with fewer person points are not fitted (flagged).
        silhouette_margin_px: the silhouette is dilated by this much before testing body points.
        bad_start_residual_mm: a first frame whose residual exceeds this is refitted from
            several root orientations and arm poses.
        seed: seed of the point subsampling.
    """

    observed_points: int = 1000
    body_points: int = 1200
    first_iterations: int = 150
    shape_iterations: int = 60
    track_iterations: int = 30
    correspondence_every: int = 5
    batch_frames: int = 8
    robust_scale_m: float = 0.03
    tangential_weight: float = 0.1
    learning_rate: float = 0.01
    body_to_points_weight: float = 0.5
    prior_weight: float = 0.01
    smooth_weight: float = 0.02
    smooth_scale_rad: float = 0.05
    smooth_scale_m: float = 0.02
    keypoint_weight: float = 0.2
    min_points: int = 300
    silhouette_margin_px: int = 4
    bad_start_residual_mm: float = 40.0
    seed: int = 0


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
        height_m: the cloud's extent along the camera's "up" (−y), metres.
        keypoints: (24, 3) metres, NaN where unknown, or None.
    """

    points: torch.Tensor
    normals: torch.Tensor
    silhouette: torch.Tensor
    pinhole: torch.Tensor
    point_count: int
    height_m: float
    keypoints: torch.Tensor | None = None


def make_observation(cloud: PointCloud, options: PoseFitOptions, device: torch.device | str = "cpu",
                     image_size: tuple[int, int] | None = None, keypoints: np.ndarray | None = None,
                     rng: np.random.Generator | None = None) -> Observation | None:
    """The fit's view of a person cloud, or None when it has fewer than ``options.min_points``.

    ``image_size`` ``(width, height)`` of the depth image bounds the silhouette (body points
    beyond it are outside the view); without it the cloud's pixel extent plus a margin is used.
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
    return Observation(
        points=as_tensor(cloud.points[pick]), normals=as_tensor(cloud.normals[pick]),
        silhouette=torch.as_tensor(_silhouette(cloud.pixels, image_size, options.silhouette_margin_px),
                                   device=device),
        pinhole=as_tensor(_fit_pinhole(cloud.points, cloud.pixels)), point_count=len(cloud),
        height_m=float(np.ptp(cloud.points[:, 1])),
        keypoints=None if keypoints is None else as_tensor(keypoints),
    )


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


@dataclasses.dataclass
class FitResult:
    """Fitted frames: pose (B, 24, 3) and trans (B, 3) in the depth-camera frame, and each
    frame's residual (B,) in mm: mean distance of its observed points to the body surface
    (each capped at 100 mm, so that a few stray points cannot dominate)."""

    pose: torch.Tensor
    trans: torch.Tensor
    residual_mm: torch.Tensor


@dataclasses.dataclass
class _Posed:
    """Body points of a batch: joints (B, 24, 3), points (B, M, 3), normals (B, M, 3)."""

    joints: torch.Tensor
    points: torch.Tensor
    normals: torch.Tensor


@dataclasses.dataclass
class _Pairs:
    """Correspondences held fixed between refreshes (indices into the batch's tensors)."""

    body_of_point: torch.Tensor   # (B, N) nearest body point of each observed point
    point_of_body: torch.Tensor   # (B, M) nearest observed point of each body point
    body_visible: torch.Tensor    # (B, M) float 0/1: body point faces the camera, in the silhouette


_SHAPE_STEP = 0.02  # phenotype step of the shape model's finite differences
_SHAPE_RELINEARISE_EVERY = 50  # shape-fit steps between linearisations


@dataclasses.dataclass
class _LinearShape:
    """First-order shape model around ``phenotype`` (6,): joints (24, 3) and points (M, 3) plus
    their Jacobians (6, 24, 3), (6, M, 3); normals (M, 3) held at the linearisation point."""

    phenotype: torch.Tensor
    joints: torch.Tensor
    points: torch.Tensor
    normals: torch.Tensor
    joint_jacobian: torch.Tensor
    point_jacobian: torch.Tensor

    def __call__(self, phenotype: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        step = phenotype - self.phenotype
        return (self.joints + torch.einsum("k,kjc->jc", step, self.joint_jacobian),
                self.points + torch.einsum("k,kmc->mc", step, self.point_jacobian), self.normals)


class PoseFitter:
    """Fits the body to observations: first frame (root, pose, phenotype), then tracking.

    Holds the body model, the phenotype (shared by all frames once :meth:`fit_first` ran)
    and the subset of body vertices the energy uses.
    """

    def __init__(self, body: BodyModel, options: PoseFitOptions | None = None) -> None:
        self.body = body
        self.options = options or PoseFitOptions()
        self.device = body.device
        self.vertex_subset = _area_weighted_subset(body, self.options.body_points, self.options.seed)
        self.weights = body.skinning_weights[self.vertex_subset]
        self.prior_weights, self.angle_bounds = _prior_tables(body.device, body.dtype)
        self.set_phenotype(body.default_phenotype())

    # ------------------------------------------------------------------ shape
    def set_phenotype(self, phenotype: torch.Tensor) -> None:
        """Fix the (6,) phenotype: precompute the bind joints, points and normals it gives."""
        self.phenotype = phenotype.detach().clone()
        with torch.no_grad():
            self._bind = self._bind_subset(self.phenotype)

    def _bind_subset(self, phenotype: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Bind joints (24, 3), bind points (M, 3) and their unit normals (M, 3) of a phenotype."""
        shape = self.body.bind_shape(phenotype)
        vertices = shape.vertices[0]
        normals = _vertex_normals(vertices, self.body.faces)[self.vertex_subset]
        return shape.joints[0], vertices[self.vertex_subset], normals

    def _linear_shape(self, phenotype: torch.Tensor) -> "_LinearShape":
        """Bind joints and points as linear functions of the phenotype around ``phenotype``
        (forward differences): Anny's full shape model costs ~0.1–0.3 s per evaluation with
        gradients on this CPU, its linearisation ~7 evaluations without."""
        with torch.no_grad():
            joints, points, normals = self._bind_subset(phenotype)
            steps = phenotype + _SHAPE_STEP * torch.eye(len(phenotype), dtype=phenotype.dtype, device=self.device)
            shifted = [self._bind_subset(step)[:2] for step in steps]
            joint_jacobian = torch.stack([(j - joints) / _SHAPE_STEP for j, _ in shifted])
            point_jacobian = torch.stack([(p - points) / _SHAPE_STEP for _, p in shifted])
        return _LinearShape(phenotype.detach().clone(), joints, points, normals, joint_jacobian, point_jacobian)

    # ------------------------------------------------------------------ posing
    def pose_body(self, root: torch.Tensor, local_pose: torch.Tensor, trans: torch.Tensor,
                  bind: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None) -> _Posed:
        """Posed joints and body points: root (B, 3, 3) rotation, local_pose (B, 23, 3) axis-angle
        of joints 1..23, trans (B, 3) metres; everything in the depth-camera frame."""
        bind_joints, bind_points, bind_normals = bind or self._bind
        pose = torch.cat([torch.zeros_like(local_pose[:, :1]), local_pose], dim=1)
        transforms, joints = self.body.skinning_transforms(pose, torch.zeros_like(trans), bind_joints[None])
        blended = torch.einsum("mj,bjrc->bmrc", self.weights, transforms[:, :, :3, :])
        points = (blended[..., :3] @ bind_points[..., None])[..., 0] + blended[..., 3]
        normals = (blended[..., :3] @ bind_normals[..., None])[..., 0]
        normals = normals / normals.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        to_camera = lambda x: x @ root.transpose(1, 2) + trans[:, None]  # noqa: E731
        return _Posed(to_camera(joints), to_camera(points), normals @ root.transpose(1, 2))

    # ------------------------------------------------------------------ energy
    def correspondences(self, posed: _Posed, observations: list[Observation]) -> _Pairs:
        """Nearest neighbours both ways (KD-trees) and which body points the camera should see."""
        points = posed.points.detach()
        body_of_point, point_of_body = [], []
        for index, observation in enumerate(observations):
            body_np, observed_np = points[index].cpu().numpy(), observation.points.cpu().numpy()
            body_of_point.append(cKDTree(body_np).query(observed_np)[1])
            point_of_body.append(cKDTree(observed_np).query(body_np)[1])
        as_index = lambda arrays: torch.as_tensor(np.stack(arrays), device=self.device)  # noqa: E731
        visible = self._visible(points, posed.normals.detach(), observations)
        return _Pairs(as_index(body_of_point), as_index(point_of_body), visible)

    def _visible(self, points: torch.Tensor, normals: torch.Tensor, observations: list[Observation]) -> torch.Tensor:
        """(B, M) float: body points facing the camera whose projection lies in the silhouette."""
        facing = (normals * points).sum(-1) < -0.1 * points.norm(dim=-1)
        inside = torch.zeros_like(facing)
        for index, observation in enumerate(observations):
            fx, fy, cx, cy = observation.pinhole
            z = points[index, :, 2].clamp_min(1e-3)
            u = torch.round(fx * points[index, :, 0] / z + cx).long()
            v = torch.round(fy * points[index, :, 1] / z + cy).long()
            height, width = observation.silhouette.shape
            in_image = (u >= 0) & (u < width) & (v >= 0) & (v < height) & (points[index, :, 2] > 0)
            hit = torch.zeros_like(in_image)
            hit[in_image] = observation.silhouette[v[in_image], u[in_image]]
            inside[index] = hit
        return (facing & inside).to(points.dtype)

    def energy(self, posed: _Posed, observations: list[Observation], pairs: _Pairs, local_pose: torch.Tensor,
               root: torch.Tensor, trans: torch.Tensor, previous: tuple[torch.Tensor, ...] | None) -> torch.Tensor:
        """Total energy (scalar) of a batch; see the module docstring for the terms."""
        options = self.options
        observed = torch.stack([o.points for o in observations])
        observed_normals = torch.stack([o.normals for o in observations])
        nearest_body = _gather(posed.points, pairs.body_of_point)
        nearest_body_normal = _gather(posed.normals, pairs.body_of_point)
        to_body = self._robust(observed - nearest_body, nearest_body_normal).mean(1)
        nearest_point = _gather(observed, pairs.point_of_body)
        nearest_point_normal = _gather(observed_normals, pairs.point_of_body)
        to_points = self._robust(posed.points - nearest_point, nearest_point_normal)
        to_points = (to_points * pairs.body_visible).sum(1) / pairs.body_visible.sum(1).clamp_min(1.0)
        total = to_body.sum() + options.body_to_points_weight * to_points.sum()
        total = total + options.prior_weight * self._prior(local_pose)
        total = total + options.smooth_weight * self._smoothness(local_pose, root, trans, previous)
        return total + options.keypoint_weight * self._keypoint_term(posed.joints, observations)

    def _robust(self, offset: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
        """Geman–McClure of a point-to-plane distance with a little tangential offset: (..., ) ∈ [0, 1)."""
        along = (offset * normal).sum(-1)
        squared = along**2 + self.options.tangential_weight * ((offset**2).sum(-1) - along**2)
        return squared / (squared + self.options.robust_scale_m**2)

    def _prior(self, local_pose: torch.Tensor) -> torch.Tensor:
        """Weighted L2 towards zero plus a stiff hinge beyond each joint's angle bound."""
        angles = local_pose.norm(dim=-1)
        beyond = torch.relu(angles - self.angle_bounds)
        return (self.prior_weights * (local_pose**2).sum(-1)).sum() + 100.0 * (beyond**2).sum()

    def _smoothness(self, local_pose: torch.Tensor, root: torch.Tensor, trans: torch.Tensor,
                    previous: tuple[torch.Tensor, ...] | None) -> torch.Tensor:
        """Squared frame-to-frame changes, scaled by their expected size; the frame before the
        batch (``previous``: local pose, root, trans) anchors its first frame."""
        if previous is not None:
            local_pose = torch.cat([previous[0], local_pose])
            root = torch.cat([previous[1], root])
            trans = torch.cat([previous[2], trans])
        if local_pose.shape[0] < 2:
            return local_pose.new_zeros(())
        options = self.options
        rotation = ((local_pose[1:] - local_pose[:-1]) ** 2).sum() + ((root[1:] - root[:-1]) ** 2).sum()
        translation = ((trans[1:] - trans[:-1]) ** 2).sum()
        return rotation / options.smooth_scale_rad**2 + translation / options.smooth_scale_m**2

    def _keypoint_term(self, joints: torch.Tensor, observations: list[Observation]) -> torch.Tensor:
        """Robust distance of fitted joints to the given 3-D keypoints (zero where none)."""
        total = joints.new_zeros(())
        for index, observation in enumerate(observations):
            if observation.keypoints is None:
                continue
            known = torch.isfinite(observation.keypoints).all(-1)
            squared = ((joints[index, known] - observation.keypoints[known]) ** 2).sum(-1)
            total = total + (squared / (squared + self.options.robust_scale_m**2)).sum()
        return total

    # ------------------------------------------------------------------ fitting
    def fit(self, observations: list[Observation], root: torch.Tensor, local_pose: torch.Tensor,
            trans: torch.Tensor, iterations: int, previous: tuple[torch.Tensor, ...] | None = None,
            fit_shape: bool = False, learning_rate: float | None = None) -> FitResult:
        """Minimise the energy of a batch from an initial root (B, 3, 3), local pose (B, 23, 3)
        and trans (B, 3); with ``fit_shape`` the phenotype is fitted too and then kept."""
        learning_rate = learning_rate or self.options.learning_rate
        delta = torch.zeros_like(trans, requires_grad=True)
        local_pose = local_pose.detach().clone().requires_grad_(True)
        trans = trans.detach().clone().requires_grad_(True)
        groups = [{"params": [delta, trans], "lr": learning_rate}, {"params": [local_pose], "lr": 2 * learning_rate}]
        shape_logit = None
        if fit_shape:
            shape_logit = torch.logit(self.phenotype.clamp(0.02, 0.98)).requires_grad_(True)
            groups.append({"params": [shape_logit], "lr": 0.1})
        optimiser = torch.optim.Adam(groups)
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, max(iterations, 1), eta_min=0.0)
        pairs = None
        shape_model = None
        for step in range(iterations):
            bind = None
            if fit_shape:
                if step % _SHAPE_RELINEARISE_EVERY == 0:
                    shape_model = self._linear_shape(torch.sigmoid(shape_logit).detach())
                bind = shape_model(torch.sigmoid(shape_logit))
            rotation = skeleton.axis_angle_to_matrix(delta) @ root
            posed = self.pose_body(rotation, local_pose, trans, bind)
            if pairs is None or step % self.options.correspondence_every == 0:
                pairs = self.correspondences(posed, observations)
            loss = self.energy(posed, observations, pairs, local_pose, rotation, trans, previous)
            if fit_shape:
                loss = loss + 0.1 * ((torch.sigmoid(shape_logit) - 0.5) ** 2).sum()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            schedule.step()
        if fit_shape:
            self.set_phenotype(torch.sigmoid(shape_logit))
        with torch.no_grad():
            rotation = skeleton.axis_angle_to_matrix(delta) @ root
            pose = torch.cat([skeleton.matrix_to_axis_angle(rotation)[:, None], local_pose], dim=1)
            return FitResult(pose.detach(), trans.detach(), self.residual_mm(pose, trans, observations))

    def residual_mm(self, pose: torch.Tensor, trans: torch.Tensor, observations: list[Observation]) -> torch.Tensor:
        """(B,) mean distance (mm, each capped at 100) of observed points to the posed body."""
        with torch.no_grad():
            posed = self.pose_body(skeleton.axis_angle_to_matrix(pose[:, 0]), pose[:, 1:], trans)
            pairs = self.correspondences(posed, observations)
            observed = torch.stack([o.points for o in observations])
            offset = observed - _gather(posed.points, pairs.body_of_point)
            along = (offset * _gather(posed.normals, pairs.body_of_point)).sum(-1).abs()
            return 1000.0 * along.clamp_max(0.1).mean(1)

    def fit_first(self, observation: Observation) -> FitResult:
        """First frame: root from the points (upright, facing the camera, A-pose), then root and
        pose, then the phenotype jointly with them. A residual above
        ``bad_start_residual_mm`` retries from four headings × three arm poses and keeps the best."""
        options = self.options
        self.set_phenotype(self.stature_phenotype(observation.height_m + HIDDEN_SOLE_M))
        root, local_pose, trans = initial_guesses(observation, headings=(0.0,), arm_drops=(A_POSE_ARM_DROP,))
        result = self.fit([observation], root, local_pose, trans, options.first_iterations, learning_rate=0.03)
        if float(result.residual_mm[0]) > options.bad_start_residual_mm:
            result = self._fit_from_candidates(observation)
        root = skeleton.axis_angle_to_matrix(result.pose[:, 0])
        return self.fit([observation], root, result.pose[:, 1:], result.trans, options.shape_iterations,
                        fit_shape=True)

    def stature_phenotype(self, stature_m: float) -> torch.Tensor:
        """The average phenotype with its ``height`` parameter set so that the bind body (standing)
        is ``stature_m`` tall (interpolated over a grid of heights; clamped to 0..1)."""
        grid = torch.linspace(0.0, 1.0, 5, dtype=self.body.dtype, device=self.device)
        statures = []
        with torch.no_grad():
            for height in grid:
                vertices = self.body.bind_shape(self.body.phenotype(height=float(height))).vertices[0]
                statures.append(float(vertices[:, 1].max() - vertices[:, 1].min()))
        height = float(np.interp(stature_m, statures, grid.cpu().numpy()))
        return self.body.phenotype(height=height)

    def _fit_from_candidates(self, observation: Observation) -> FitResult:
        """Fit every candidate start of :func:`initial_guesses` as one batch; the lowest residual wins."""
        headings = (0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi)
        arm_drops = (A_POSE_ARM_DROP, 0.0, 1.3)
        root, local_pose, trans = initial_guesses(observation, headings, arm_drops)
        candidates = [observation] * root.shape[0]
        result = self.fit(candidates, root, local_pose, trans, self.options.first_iterations, learning_rate=0.03)
        best = int(torch.argmin(result.residual_mm))
        return FitResult(result.pose[best:best + 1], result.trans[best:best + 1], result.residual_mm[best:best + 1])

    def track(self, observations: list[Observation], previous: FitResult, before_previous: FitResult | None) -> FitResult:
        """Fit a batch of consecutive later frames, initialised by extrapolating the last two fitted
        frames at constant velocity (root rotation, trans; local pose held) and anchored to the last."""
        root_last = skeleton.axis_angle_to_matrix(previous.pose[-1:, 0])
        steps = torch.arange(1, len(observations) + 1, dtype=root_last.dtype, device=self.device)
        earlier = previous if len(previous.pose) > 1 else before_previous
        row = -2 if len(previous.pose) > 1 else -1
        if earlier is None:
            velocity, trans_velocity = torch.zeros(1, 3, device=self.device), torch.zeros(1, 3, device=self.device)
        else:
            root_before = skeleton.axis_angle_to_matrix(earlier.pose[row:][:1, 0])
            velocity = skeleton.matrix_to_axis_angle(root_last @ root_before.transpose(1, 2))
            trans_velocity = previous.trans[-1:] - earlier.trans[row:][:1]
        root = skeleton.axis_angle_to_matrix(steps[:, None] * velocity) @ root_last
        trans = previous.trans[-1:] + steps[:, None] * trans_velocity
        local_pose = previous.pose[-1:, 1:].expand(len(observations), -1, -1)
        anchor = (previous.pose[-1:, 1:], root_last, previous.trans[-1:])
        return self.fit(observations, root, local_pose, trans, self.options.track_iterations, previous=anchor)


def initial_guesses(observation: Observation, headings: tuple[float, ...],
                    arm_drops: tuple[float, ...]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Starting roots (C, 3, 3), local poses (C, 23, 3) and trans (C, 3) for a first frame:
    upright (up = −camera y), turned by each heading (radians about the body's up axis; 0 faces
    the camera), arms lowered from the T-pose by each arm drop; the pelvis a little behind
    the points' centroid (the camera sees the body's front)."""
    device, dtype = observation.points.device, observation.points.dtype
    centroid = observation.points.mean(0)
    pelvis = centroid + torch.tensor([0.0, 0.0, 0.08], device=device, dtype=dtype)
    roots, poses = [], []
    for heading in headings:
        turn = skeleton.axis_angle_to_matrix(torch.tensor([0.0, heading, 0.0], dtype=dtype))
        for drop in arm_drops:
            pose = torch.zeros(NUM_JOINTS - 1, 3, dtype=dtype)
            pose[JOINT_INDEX["left_shoulder"] - 1, 2] = -drop
            pose[JOINT_INDEX["right_shoulder"] - 1, 2] = drop
            roots.append(FACING_CAMERA.to(dtype) @ turn)
            poses.append(pose)
    count = len(roots)
    return (torch.stack(roots).to(device), torch.stack(poses).to(device), pelvis.expand(count, 3).clone())


def _gather(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """values (B, K, 3) gathered at index (B, L) → (B, L, 3)."""
    return torch.gather(values, 1, index[..., None].expand(-1, -1, values.shape[-1]))


def _vertex_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(V, 3) area-weighted unit vertex normals of a mesh (V, 3), faces (F, 3)."""
    corners = vertices[faces]
    face_normals = torch.linalg.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals = torch.zeros_like(vertices).index_add_(0, faces.reshape(-1), face_normals.repeat_interleave(3, 0))
    return normals / normals.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def _area_weighted_subset(body: BodyModel, count: int, seed: int) -> torch.Tensor:
    """(M,) indices of ``count`` distinct vertices drawn with probability ∝ their surface area."""
    with torch.no_grad():
        vertices = body.bind_shape(body.default_phenotype()).vertices[0]
        corners = vertices[body.faces]
        areas = torch.linalg.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]).norm(dim=-1)
        vertex_area = torch.zeros(len(vertices), dtype=areas.dtype, device=areas.device)
        vertex_area.index_add_(0, body.faces.reshape(-1), areas.repeat_interleave(3))
    probability = (vertex_area / vertex_area.sum()).cpu().numpy().astype(np.float64)
    rng = np.random.default_rng(seed)
    chosen = rng.choice(len(probability), min(count, len(probability)), replace=False, p=probability / probability.sum())
    return torch.as_tensor(np.sort(chosen), device=body.device)


def _prior_tables(device: torch.device, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """(23,) prior weights and (23,) angle bounds of joints 1..23."""
    names = skeleton.JOINT_NAMES[1:]
    weights = torch.tensor([_PRIOR_WEIGHTS.get(n, _DEFAULT_PRIOR_WEIGHT) for n in names], dtype=dtype, device=device)
    bounds = torch.tensor([_ANGLE_BOUNDS.get(n, _DEFAULT_ANGLE_BOUND) for n in names], dtype=dtype, device=device)
    return weights, bounds
