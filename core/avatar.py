"""The avatar folder: one self-describing file that holds a fitted PINA avatar.

``AVATAR/avatar.pt`` (torch, loadable with ``weights_only=True``) holds the network
weights, the configuration, the subject's canonical body (vertices, faces, skinning
weights, joints, phenotype), the per-frame optimised poses with the recording frame each
belongs to, and the format version; ``AVATAR/avatar.json`` repeats the metadata for
people and other tools. Nothing needs the recording to load it. The file is written under
a temporary name and renamed, so a crash never leaves a half avatar behind.

Poses are in the recording's depth-camera frame (metres); the canonical space is
:mod:`core.skeleton`'s with the body in the Da-pose.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
import typing
from dataclasses import asdict
from pathlib import Path

import numpy as np
import scipy.spatial
import torch
import trimesh

from core.fit import FitConfig, FitData, build_model, cpu_compute, save_atomic
from core.deformer import Deformer, posed_sdf
from core.meshing import extract_mesh, extract_mesh_near
from core.networks import pose_condition
from core.pina import CanonicalBody, PinaModel
from core.rig import Rig, blended_transforms, rig_avatar
from core.skeleton import NUM_JOINTS, PARENTS

AVATAR_FILE = "avatar.pt"
FORMAT_VERSION = 1
GUIDE_RESOLUTION = 128  # grid of the canonical mesh that guides posed meshing (about 1.5 cm cells)
GUIDE_NEIGHBOURS = 8  # nearest guide vertices whose canonical points may start a search
GUIDE_SEPARATION_M = 0.05  # a neighbour starts its own search only this far (canonical) from the others
GUIDE_BONE_WEIGHT = 0.2  # a starting bone searches only where its part of the body weighs this much


class AvatarError(Exception):
    """An avatar folder that cannot be used (missing, truncated, another version)."""


def config_from_dict(values: dict) -> FitConfig:
    """Rebuild a (nested) :class:`FitConfig` from ``asdict`` output."""
    return _dataclass_from_dict(FitConfig, values)


def _dataclass_from_dict(cls, values: dict):
    types = typing.get_type_hints(cls)
    kwargs = {}
    for name, value in values.items():
        field_type = types.get(name)
        if field_type is None:
            continue  # a field this version no longer has
        nested = dataclasses.is_dataclass(field_type) and isinstance(value, dict)
        kwargs[name] = _dataclass_from_dict(field_type, value) if nested else value
    return cls(**kwargs)


class Avatar:
    """A fitted avatar: the model, the body model it skins with, and its training poses."""

    def __init__(self, model: PinaModel, body_model, config: FitConfig, frame_indices: np.ndarray,
                 meta: dict) -> None:
        self.model = model.eval()
        self.body_model = body_model
        self.config = config
        self.frame_indices = frame_indices
        self.meta = meta
        self._guides: dict[int, Rig] = {}

    @property
    def device(self) -> torch.device:
        return self.model.box_min.device

    # ------------------------------------------------------------------ files
    @staticmethod
    def save(model: PinaModel, data: FitData, config: FitConfig, folder: str | Path, *,
             recording: str | None = None, preset: str | None = None) -> Path:
        """Write ``folder/avatar.pt`` and ``folder/avatar.json`` (atomically)."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        body = {f.name: getattr(data.body, f.name).detach().cpu() for f in dataclasses.fields(CanonicalBody)}
        meta = {"format": "pina-studio avatar", "version": FORMAT_VERSION, "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "recording": recording, "preset": preset, "frames": int(len(data.frames))}
        payload = {"meta": meta, "config": asdict(config), "state": {k: v.cpu() for k, v in model.state_dict().items()},
                   "body": body, "frame_indices": torch.from_numpy(data.frameset.frame_indices[data.frames])}
        save_atomic(payload, folder / AVATAR_FILE)
        (folder / "avatar.json").write_text(json.dumps({**meta, "config": asdict(config)}, indent=2))
        return folder / AVATAR_FILE

    @staticmethod
    def load(folder: str | Path, body_model, device: str | torch.device = "cpu") -> "Avatar":
        """Load an avatar folder (or its ``avatar.pt``); raises AvatarError with one sentence."""
        path = Path(folder)
        path = path / AVATAR_FILE if path.is_dir() else path
        if not path.exists():
            raise AvatarError(f"There is no avatar at {folder}: run `pina-studio fit` first.")
        try:
            payload = torch.load(path, map_location="cpu", weights_only=True)
            meta = payload["meta"]
        except Exception:  # torch raises many types for a damaged file
            raise AvatarError(f"{path} is damaged or not a PINA Studio avatar; fit it again.") from None
        if meta.get("version") != FORMAT_VERSION:
            raise AvatarError(f"{path} was written by another version of PINA Studio "
                              f"(format {meta.get('version')}, this one reads {FORMAT_VERSION}); fit it again.")
        config = config_from_dict(payload["config"])
        body = CanonicalBody(**payload["body"])
        state = payload["state"]
        data = FitData(frameset=None, frames=np.zeros(0, int), poses=state["base_poses"], trans=state["base_trans"],
                       body=body)
        model = build_model(data, config, body_model)
        model.load_state_dict(state)
        return Avatar(model.to(device), body_model, config, payload["frame_indices"].numpy(), meta)

    # ------------------------------------------------------------------ poses
    def frame_pose(self, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Optimised (pose (24, 3), trans (3,)) of training frame ``k`` (camera frame)."""
        pose, trans = self.model.poses(torch.tensor([k], device=self.device))
        return pose[0].detach(), trans[0].detach()

    def mean_pose(self) -> torch.Tensor:
        """(24, 3) mean training pose: the conditioning of the canonical mesh."""
        pose, _ = self.model.poses()
        return pose.mean(0).detach()

    # ------------------------------------------------------------------ meshes
    def canonical_mesh(self, resolution: int = 256, pose: torch.Tensor | None = None) -> trimesh.Trimesh:
        """The canonical (Da-pose) surface by MISE, conditioned on ``pose`` (mean if None)."""
        pose = self.mean_pose() if pose is None else pose.to(self.device)
        condition = pose_condition(pose[None])

        def sdf(points: torch.Tensor) -> torch.Tensor:
            return self.model.sdf(points, condition.expand(len(points), -1))

        bounds = (self.model.box_min.cpu().numpy(), self.model.box_max.cpu().numpy())
        with torch.no_grad(), cpu_compute(self.device, self.config.threads):
            return extract_mesh(sdf, bounds, resolution=resolution, device=self.device, band=1.5)

    def posed_mesh(self, pose: torch.Tensor, trans: torch.Tensor, resolution: int = 256,
                   rig: Rig | None = None) -> trimesh.Trimesh:
        """The surface in a pose (any world frame; training poses are in the camera frame) by
        correspondence search on a posed grid: keeps the pose-dependent shape (PINA's
        animation, paper sec. 3.3).

        ``rig`` (default: :meth:`guide_rig` at this resolution, at most ``GUIDE_RESOLUTION``)
        skinned into the pose is a guide, never the answer: the posed SDF is evaluated only
        in a narrow band around it (:func:`core.meshing.extract_mesh_near`, which follows the
        surface where it leaves the band), and each query's correspondence search starts
        from its nearest guide vertices mapped back to canonical space and from the starting
        bones that can reach it (:class:`PosedGuide`) instead of from all nine bones; queries
        that find no root there fall back to all nine.
        """
        pose, trans = pose.to(self.device).reshape(1, 24, 3), trans.to(self.device).reshape(1, 3)
        rig = self.guide_rig(min(resolution, GUIDE_RESOLUTION)) if rig is None else rig
        with torch.no_grad():
            body = self.body_model.forward(pose, trans, self.model_phenotype()).vertices[0]
            tfs = self.model.transforms(pose, trans)
        margin = self.config.model.box_margin_m
        bounds = ((body.min(0).values - margin).cpu().numpy(), (body.max(0).values + margin).cpu().numpy())
        guide = PosedGuide(rig, tfs, self.model.deformer)
        condition = pose_condition(pose).detach()
        deformer = self.model.deformer

        def sdf(points: torch.Tensor) -> torch.Tensor:
            starts = guide.starts(points)[None]
            result = posed_sdf(self.model.sdf, deformer, points[None], tfs, condition, starts=starts)
            values, missing = result.sdf[0], (~result.valid[0]).nonzero()[:, 0]
            if len(missing):
                values[missing] = posed_sdf(self.model.sdf, deformer, points[missing][None], tfs, condition).sdf[0]
            return values

        voxel = float(np.min((bounds[1] - bounds[0]) / resolution))
        dilation = max(1, math.ceil(guide.spacing / voxel))
        with torch.no_grad(), cpu_compute(self.device, self.config.threads):
            deformer.prepare(self.model.skinning, tfs)
            return extract_mesh_near(sdf, bounds, guide.surface_points, resolution=resolution, dilation=dilation,
                                     device=self.device)

    def guide_rig(self, resolution: int = GUIDE_RESOLUTION) -> Rig:
        """The rig (:func:`core.rig.rig_avatar`, mean-pose conditioning) that guides
        :meth:`posed_mesh`; built once per resolution and kept."""
        if resolution not in self._guides:
            self._guides[resolution] = rig_avatar(self, resolution)
        return self._guides[resolution]

    def model_phenotype(self) -> torch.Tensor:
        return self.model.body.phenotype.to(self.device)


class PosedGuide:
    """A rig skinned into one pose, to seed the posed SDF's correspondence search.

    ``transforms`` (1, 24, 4, 4) canonical → posed; ``deformer`` the avatar's, prepared with
    them before :meth:`starts` is called (its starting bones and search weights). Each
    guide vertex knows its canonical point ``v_c``, its posed point ``v_d`` and
    its blended transform ``A``; a posed query ``x_d`` near it starts the search at
    ``v_c + A⁻¹ (x_d − v_d)``, within millimetres of the root of the surface the guide
    vertex belongs to. Other parts may pass through the same spot (a raised thigh through
    the skirt that covers it in canonical space): each starting bone i also starts a
    search from ``B_i⁻¹ x_d`` as SNARF's do, but only where
    that start lies in bone i's part of the canonical body (the joints it is the nearest
    starting bone of weigh at least ``GUIDE_BONE_WEIGHT`` there): elsewhere that bone's
    transform cannot carry a canonical point to ``x_d``.
    """

    def __init__(self, rig: Rig, transforms: torch.Tensor, deformer: Deformer) -> None:
        init_bones = deformer.config.init_bones
        blended = blended_transforms(rig, transforms)[0]  # (V, 3, 4)
        device, dtype = blended.device, blended.dtype
        self.canonical = torch.as_tensor(rig.vertices, device=device, dtype=dtype)
        self.posed = (blended[:, :, :3] @ self.canonical[:, :, None])[..., 0] + blended[:, :, 3]
        self.inverse = torch.linalg.inv(blended[:, :, :3])
        self.bone_inverse = torch.linalg.inv(transforms[0, list(init_bones)])  # (I, 4, 4)
        starting_bone = torch.as_tensor(_starting_bones(init_bones), device=device)
        self._bone_parts = (starting_bone[:, None] == torch.arange(len(init_bones), device=device)).to(dtype)  # (J, I)
        self._search_weights = deformer.search_weights
        self._tree = scipy.spatial.cKDTree(self.posed.cpu().numpy())
        corners = rig.vertices[rig.faces]
        self.surface_points = np.concatenate([self.posed.cpu().numpy(), _posed_centroids(self.posed, rig.faces)])
        self.spacing = float(np.linalg.norm(corners[:, 0] - corners[:, 1], axis=1).mean()) / 2

    def starts(self, points: torch.Tensor) -> torch.Tensor:
        """(N, K + I, 3) canonical starts for (N, 3) posed points: from their K nearest guide
        vertices (NaN for one within ``GUIDE_SEPARATION_M`` of a nearer one's start: it would
        find the same root), then ``B_i⁻¹ x_d`` for the starting bones of the nearest vertex
        (NaN for the others)."""
        _, nearest = self._tree.query(points.cpu().numpy(), k=GUIDE_NEIGHBOURS)
        nearest = torch.from_numpy(nearest).to(points.device)
        offsets = points[:, None, :] - self.posed[nearest]
        starts = self.canonical[nearest] + (self.inverse[nearest] @ offsets[..., None])[..., 0]
        kept = torch.zeros(nearest.shape, dtype=torch.bool, device=points.device)
        kept[:, 0] = True
        for k in range(1, GUIDE_NEIGHBOURS):
            gaps = (starts[:, k : k + 1] - starts[:, :k]).norm(dim=-1)
            kept[:, k] = ((gaps > GUIDE_SEPARATION_M) | ~kept[:, :k]).all(dim=-1)
        bone_starts = torch.einsum("irc,nc->nir", self.bone_inverse[:, :3, :3], points) + self.bone_inverse[:, :3, 3]
        starts = torch.cat([starts, bone_starts], dim=1)
        kept = torch.cat([kept, self._reachable(bone_starts)], dim=1)
        return torch.where(kept[..., None], starts, torch.full_like(starts, torch.nan))


    def _reachable(self, bone_starts: torch.Tensor) -> torch.Tensor:
        """(N, I) bool: bone i's start (N, I, 3) lies where its part weighs ``GUIDE_BONE_WEIGHT`` or more."""
        weights = self._search_weights(bone_starts.reshape(-1, 3)) @ self._bone_parts  # (N·I, I)
        own = weights.reshape(*bone_starts.shape[:2], -1).diagonal(dim1=1, dim2=2)
        return own >= GUIDE_BONE_WEIGHT


def _starting_bones(init_bones: tuple[int, ...]) -> list[int]:
    """Per joint, the position in ``init_bones`` of the nearest starting bone among the joint
    and its ancestors (a wrist → its elbow, the spine → the pelvis); -1 where none is."""
    mapped = []
    for joint in range(NUM_JOINTS):
        while joint >= 0 and joint not in init_bones:
            joint = PARENTS[joint]
        mapped.append(init_bones.index(joint) if joint >= 0 else -1)
    return mapped


def _posed_centroids(vertices: torch.Tensor, faces: np.ndarray) -> np.ndarray:
    """(F, 3) centroids of the faces of the posed vertices (V, 3)."""
    return vertices[torch.as_tensor(faces, device=vertices.device)].mean(1).cpu().numpy()
