"""Loose garments: the smooth, hip-hung skinning target away from the body, the tear measure,
and every mesh of a skirt avatar — canonical, fast-animated, exact-posed, exported — closed
and manifold.

The skirt avatar is built cheaply (as in ``tests/test_animate.py``): its SDF is the canonical
body united with an analytic A-line skirt that spans the legs and runs out through the floor of
the canonical box (so meshing has to close it there), and its skinning network is trained for
a hundred steps on :func:`core.model.loose.garment_weights`.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh
from torch import nn

from core.avatar.avatar import Avatar
from core.avatar.drape import ARMS, drape, garment_drape, hang_arms
from core.avatar.rig import pose_transforms, rig_avatar, skin
from core.body.body import BodyModel
from core.body.body_sdf import BodySDF
from core.body.skeleton import JOINT_INDEX as J
from core.export import gltf as gltf_module
from core.export.animate import animate
from core.export.gltf import export_glb, read_posed_vertices
from core.fit.config import PRESETS
from core.mesh.meshing import check_closed
from core.model.compute import cpu_compute
from core.model.loose import (
    LOOSE_FROM_M,
    LOWER_BODY,
    WAIST_SHARE,
    diffused_weights,
    garment_weights,
    loose_edges,
    tear_cm,
)
from core.model.pina import PinaModel, canonical_body
from core.motion.motion import Motion

CONFIG = replace(PRESETS["tiny"], threads=1)
RESOLUTION = 40
WAIST_Y = 0.05  # canonical metres: the skirt's top, just above the pelvis joint


@pytest.fixture(scope="module")
def body_model():
    return BodyModel.load()


@pytest.fixture(scope="module")
def body(body_model):
    return canonical_body(body_model, body_model.default_phenotype())


def test_far_from_the_body_the_target_spreads_over_both_legs_and_hangs_from_the_hips(body):
    vertices, weights = body.vertices.double(), body.weights.double()
    low = float(vertices[:, 1].min())
    knees = torch.tensor([[0.0, 0.5 * low, 0.25],   # in front of the knees, midway between them
                          [0.0, 0.5 * low, 0.05]], dtype=torch.float64)  # between the knees
    target = garment_weights(knees, vertices, weights).numpy()
    diffused = diffused_weights(knees, vertices, weights).numpy()
    near = vertices[::50] + 0.002  # on the body: the diffused weights themselves
    assert np.allclose(garment_weights(near, vertices, weights).numpy(),
                       diffused_weights(near, vertices, weights).numpy(), atol=1e-9)
    assert np.allclose(target.sum(1), 1.0)
    shins = [J["left_knee"], J["right_knee"], J["left_ankle"], J["right_ankle"]]
    for row, body_row in zip(target, diffused):
        assert abs(row[J["left_hip"]] - row[J["right_hip"]]) < 0.15  # both thighs alike, not one
        assert row[shins].sum() < 0.5 * body_row[shins].sum()  # hung from the hips, not from the shins
        assert row[J["pelvis"]] > body_row[J["pelvis"]] + 0.05  # and from the waist
    assert 0.0 < WAIST_SHARE < 1.0 and set(LOWER_BODY) >= {J["pelvis"], J["left_hip"], J["right_hip"]}


def test_a_point_between_hand_and_thigh_keeps_its_arm_share(body):
    vertices, weights = body.vertices.double(), body.weights.double()
    wrist = vertices[weights[:, J["left_wrist"]].argmax()]
    point = (wrist + torch.tensor([0.0, 0.0, 0.08], dtype=torch.float64))[None]
    arm = [J[name] for name in ("left_shoulder", "left_elbow", "left_wrist", "left_hand")]
    target = garment_weights(point, vertices, weights).numpy()[0]
    diffused = diffused_weights(point, vertices, weights).numpy()[0]
    assert target[arm].sum() == pytest.approx(diffused[arm].sum(), abs=1e-9)


def test_tear_is_the_largest_stretch_of_a_loose_edge():
    canonical = np.array([[0.0, 0, 0], [0.01, 0, 0], [0.0, 0.01, 0]])
    posed = canonical.copy()
    posed[1, 0] = 0.04  # edge 0-1 stretched by 3 cm, edge 1-2 too but less
    edges = np.array([[0, 1], [0, 2]])
    assert tear_cm(canonical, posed, edges) == pytest.approx(3.0)
    assert tear_cm(canonical, canonical * 0.5, edges) == 0.0  # shrinking opens no gap
    assert tear_cm(canonical, posed, np.zeros((0, 2), np.int64)) == 0.0


class SkirtSDF(nn.Module):
    """The canonical body's signed distance united with an A-line skirt (metres, approximate):
    a cone about the vertical through the pelvis, radius 0.17 m at the waist widening by 0.3 m per
    metre down, capped at the waist and open below (it leaves the canonical box's floor)."""

    def __init__(self, vertices: torch.Tensor, faces: torch.Tensor) -> None:
        super().__init__()
        self.body = BodySDF(vertices, faces)

    def forward(self, points: torch.Tensor, condition: torch.Tensor, pose_index: torch.Tensor | None = None
                ) -> torch.Tensor:
        radius = 0.17 + 0.3 * (WAIST_Y - points[:, 1]).clamp(min=0.0)
        around = torch.sqrt(points[:, 0] ** 2 + (points[:, 2] - 0.02) ** 2)
        skirt = torch.maximum((around - radius) * 0.95, points[:, 1] - WAIST_Y)
        return torch.minimum(self.body.signed_distance(points), skirt)


@pytest.fixture(scope="module")
def skirt_avatar(body_model, body, tmp_path_factory):
    """A skirt avatar (module doc) with three rest training poses."""
    torch.manual_seed(0)
    poses, trans = torch.zeros(3, 24, 3), torch.zeros(3, 3)
    model = PinaModel(CONFIG.model, body, poses, trans, body_model.skinning_transforms)
    low, high = model.box_min, model.box_max
    samples = low + (high - low) * torch.rand(4096, 3)
    targets = garment_weights(samples.double(), body.vertices.double(), body.weights.double()).float()
    optimizer = torch.optim.Adam(model.skinning.parameters(), lr=3e-3)
    with cpu_compute(torch.device("cpu"), 1):
        for _step in range(100):
            rows = torch.randint(len(samples), (1024,))
            loss = ((model.skinning(samples[rows]) - targets[rows]) ** 2).sum(-1).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    model.sdf = SkirtSDF(body.vertices, body.faces)
    return Avatar(model, body_model, CONFIG, np.arange(3), {})


def squat(frames: int = 2) -> Motion:
    """Both thighs raised 1.2 rad and the knees bent 1.5 (y-up world, standing at the origin)."""
    poses = np.zeros((frames, 24, 3))
    depth = np.linspace(0.5, 1.0, frames)
    for side in ("left", "right"):
        poses[:, J[f"{side}_hip"], 0] = -1.2 * depth
        poses[:, J[f"{side}_knee"], 0] = 1.5 * depth
    return Motion(poses, np.zeros((frames, 3)), 30.0, "squat")


def test_every_mesh_of_a_skirt_avatar_is_closed_and_manifold(skirt_avatar, tmp_path):
    canonical = skirt_avatar.canonical_mesh(RESOLUTION)
    low = skirt_avatar.model.box_min.numpy()
    assert canonical.vertices[:, 1].min() < low[1]  # the skirt met the box's floor and was capped below it
    check = check_closed(canonical.vertices, canonical.faces)
    assert check.closed and check.components == 1, check.summary()
    rig = rig_avatar(skirt_avatar, RESOLUTION, mesh=canonical)
    for mode in ("fast", "exact"):
        for frame in animate(skirt_avatar, squat(), mode, RESOLUTION, rig=rig):
            check = check_closed(frame.vertices, frame.faces)
            assert check.closed and check.components == 1, f"{mode} frame {frame.index}: {check.summary()}"
    path = export_glb(skirt_avatar, tmp_path / "skirt.glb", [squat()], rig=rig)
    exported = trimesh.load(path, force="mesh")
    assert check_closed(exported.vertices, exported.faces).closed


def test_the_skirts_loose_part_tears_less_than_the_body_wide_target_allows(skirt_avatar, body):
    """Fast mode's top-4 weights of the trained field on the skirt's loose part: the squat opens
    no gap wider than a few centimetres (a field tied to one leg per side opens tens)."""
    rig = rig_avatar(skirt_avatar, RESOLUTION)
    edges = loose_edges(rig.vertices, rig.faces, body.vertices.numpy(), body.weights.numpy())
    assert len(edges) > 100
    distance = np.linalg.norm(rig.vertices[edges[:, 0]][:, [0, 2]], axis=1)
    assert distance.max() > LOOSE_FROM_M
    frame = next(iter(animate(skirt_avatar, squat(1), "fast", rig=rig)))
    assert tear_cm(rig.vertices, frame.vertices, edges) < 10.0


def test_the_drape_hangs_the_skirts_front_from_the_knees_and_leaves_the_rest(skirt_avatar):
    """Under a squat the skirt's front, which skinning carries forward past the knees, hangs from
    them instead; points that are not garment, and every point of a standing pose, stay as skinned."""
    rig = rig_avatar(skirt_avatar, RESOLUTION)
    garment = garment_drape(skirt_avatar, rig.vertices)
    for motion, lifted in ((Motion(np.zeros((1, 24, 3)), np.zeros((1, 3)), 30.0, "stand"), False), (squat(1), True)):
        transforms = pose_transforms(skirt_avatar, motion.poses, motion.trans)
        skinned = skin(rig, transforms)
        draped = drape(garment, skinned, transforms)
        moved = (draped - skinned)[0].norm(dim=-1)
        assert float(moved[garment.garment == 0].max()) == 0.0
        if not lifted:
            assert float(moved.max()) == 0.0
            continue
        front = (garment.garment > 0.5) & (torch.as_tensor(rig.vertices[:, 2]) > 0.05)
        reach = float(draped[0, front, 2].max())  # +z: forward
        assert reach < float(skinned[0, front, 2].max()) - 0.02


def test_hanging_the_arms_moves_their_share_to_the_lower_body_where_the_gate_says():
    torch.manual_seed(0)
    weights = torch.softmax(torch.randn(5, 24) * 3, dim=1)
    gate = torch.tensor([0.0, 1.0, 0.5, 1.0, 0.0])
    hung = hang_arms(weights, gate)
    torch.testing.assert_close(hung.sum(1), torch.ones(5))
    torch.testing.assert_close(hung[gate == 0], weights[gate == 0])
    assert float(hung[gate == 1][:, list(ARMS)].abs().max()) < 1e-7
    torch.testing.assert_close(hung[2, list(ARMS)], 0.5 * weights[2, list(ARMS)])
    others = [j for j in range(24) if j not in ARMS and j not in LOWER_BODY]
    torch.testing.assert_close(hung[:, others], weights[:, others])


def test_a_baked_glb_clip_carries_fast_modes_drape(skirt_avatar, tmp_path, monkeypatch):
    """With the pose-dependent shape left out, a baked clip's kept frame is fast mode's draped mesh."""
    monkeypatch.setattr(gltf_module, "_project_to_surface", lambda avatar, vertices, pose: vertices)
    rig = rig_avatar(skirt_avatar, RESOLUTION)
    motion = squat(2)
    path = export_glb(skirt_avatar, tmp_path / "baked.glb", [motion], baked=motion, rig=rig)
    fast = list(animate(skirt_avatar, motion, "fast", rig=rig))
    for frame in range(motion.num_frames):
        viewer = read_posed_vertices(path, 0, frame)
        assert np.linalg.norm(viewer - fast[frame].vertices, axis=1).max() < 1e-3  # metres
