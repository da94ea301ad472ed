"""Where the appearance bench's masked PSNR goes: renders of kept-out frames, one suspect at a time.

On the bench's cached printed capture and fitted avatar (``bench/appearance_bench.py --cache``,
already baked), for each evaluated frame, the masked PSNR (dB, one per-channel gain per
frame, as the bench) of:

* ``truth shaded``: the TRUE surface with the TRUE albedo, Lambert-shaded by the capture's own
  light and times the frame's true exposure gain, through the bench's renderer: checks the
  bench itself (should be near the noise's ceiling);
* ``truth albedo``: the TRUE surface with the TRUE albedo, unshaded: the best an albedo texture
  rendered without light can do (the cost of the capture's shading);
* ``truth x bake light``: the same times the light the bake fitted (on the true normals): is the light right?
* ``same, 1 px off``: that render shifted by one pixel sideways: how much a 1 px misregistration costs;
* ``avatar``: the baked avatar as the bench renders it (fitted pose where the frame trained the
  shape, else the tracker's);
* ``avatar lit``: the same, times the light model stored with the texture (if the bake stored one);
* ``avatar fitted`` / ``avatar tracked``: on frames that trained the shape, the avatar in the
  fitted pose and in the tracker's pose of the same frame (the cost of pose error);
* ``avatar shift``: the avatar's render shifted by the best whole-pixel 2-D offset (±3 px);

each also inside the person's mask eroded by 2 px (silhouette pixels left out).

    .venv/bin/python bench/appearance_breakdown.py --cache /tmp/s41E/bench --subject trousers
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))


def masked_psnr(predicted: np.ndarray, image: np.ndarray, mask: np.ndarray) -> float:
    """PSNR (dB) inside ``mask`` after one least-squares gain per channel (as the bench)."""
    gain = (image[mask] * predicted[mask]).sum(0) / np.maximum((predicted[mask] ** 2).sum(0), 1e-9)
    mse = ((np.clip(predicted[mask] * gain, 0, 255) - image[mask]) ** 2).mean()
    return float(10 * np.log10(255.0**2 / mse))


def _true_render(truth, index: int, calibration, shaded: bool) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) the true surface's albedo (levels), optionally Lambert-shaded and drifted, and its mask."""
    import open3d as o3d

    from capture.synthetic import _AMBIENT, _LIGHT_DIRECTION_WORLD, _vertex_normals

    vertices = np.asarray(truth.vertices[index], np.float64)
    faces = truth.faces
    colour_vertices = vertices @ calibration.depth_to_color_R.T + calibration.depth_to_color_t
    table = calibration.color.ray_table
    directions = np.concatenate([np.nan_to_num(table), np.ones(table.shape[:2] + (1,), np.float32)], -1)
    rays = np.concatenate([np.zeros_like(directions), directions], -1).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(colour_vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    result = scene.cast_rays(o3d.core.Tensor(rays))
    hit = np.isfinite(result["t_hit"].numpy()) & np.isfinite(table).all(-1)
    uv = result["primitive_uvs"].numpy()[hit]
    bary = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
    corners = faces[result["primitive_ids"].numpy()[hit].astype(np.int64)]
    colour = truth.appearance.albedo(corners, bary)
    if shaded:
        normals = _vertex_normals(vertices, faces)
        normal = np.einsum("nk,nkd->nd", bary, normals[corners])
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        ray = directions[hit] @ calibration.depth_to_color_R  # depth frame, as the capture shades
        normal = np.where(((normal * ray).sum(1) > 0)[:, None], -normal, normal)
        light = np.asarray(truth.world_to_camera)[:3, :3] @ _LIGHT_DIRECTION_WORLD
        colour = colour * (_AMBIENT + (1 - _AMBIENT) * np.clip(normal @ light, 0, None))[:, None]
        colour = colour * truth.color_gains[index]
    image = np.zeros(table.shape[:2] + (3,))
    image[hit] = 255.0 * colour
    return image, hit


def _true_light(truth, index: int, calibration, light: np.ndarray) -> np.ndarray:
    """(H, W) the bake's light on the TRUE surface's normals (1 off the person)."""
    from appearance_bench import _render

    from core.export.appearance_bake import vertex_shading

    vertices = np.asarray(truth.vertices[index], np.float64)
    shade = vertex_shading(light, vertices, truth.faces, calibration)
    mesh = type("Mesh", (), {"faces": truth.faces})()
    ones = lambda mesh, face, bary: np.ones((len(face), 3))  # noqa: E731
    image, hit = _render(vertices, mesh, calibration, ones, vertex_shade=shade)
    return np.where(hit, image[..., 0], 1.0)


def _avatar_render(avatar, rig, mesh, pose, trans, calibration, light: np.ndarray | None) -> np.ndarray:
    """(H, W, 3) the baked avatar in a pose rendered into the colour camera (times ``light``'s shading where given)."""
    from appearance_bench import _render

    from core.avatar.rig import pose_transforms, skin
    from core.export.appearance import sample_texture
    from core.export.appearance_bake import vertex_shading

    posed = skin(rig, pose_transforms(avatar, pose[None], trans[None]))[0].numpy()
    shade = vertex_shading(light, posed, mesh.faces, calibration) if light is not None else None
    rendered, hit = _render(posed, mesh, calibration, sample_texture, vertex_shade=shade)
    return np.where(hit[..., None], rendered, 0.0)


def best_shift(predicted: np.ndarray, image: np.ndarray, mask: np.ndarray, radius: int = 3) -> float:
    """The best masked PSNR of ``predicted`` shifted by whole pixels within ±``radius``."""
    best = -np.inf
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            best = max(best, masked_psnr(np.roll(predicted, (dy, dx), axis=(0, 1)), image, mask))
    return best


def main() -> None:
    import torch
    import trimesh
    from scipy import ndimage

    from app.commands.common import load_avatar as _load_avatar
    from capture.mkv_reader import MkvReader
    from capture.synthetic import load_ground_truth
    from core.avatar.rig import rig_avatar
    from core.export.appearance import load_appearance
    from core.export.appearance_bake import load_light
    from core.tracking.pose_init import PoseTrack, poses_path

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cache", type=Path, required=True)
    parser.add_argument("--subject", default="trousers")
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--preset", default="fast")
    parser.add_argument("--keep-out", type=int, default=10)
    parser.add_argument("--eval-frames", type=int, default=6)
    args = parser.parse_args()
    folder = args.cache / f"{args.subject}_{args.frames}"
    recording, avatar_dir = folder / "capture.mkv", folder / f"avatar_{args.preset}"
    avatar = _load_avatar(avatar_dir, "cpu")
    mesh = load_appearance(avatar_dir)
    light = load_light(avatar_dir)
    truth = load_ground_truth(recording)
    track = PoseTrack.load(poses_path(recording))
    rig = rig_avatar(avatar, mesh=trimesh.Trimesh(mesh.vertices, mesh.faces, process=False))
    trained = {int(i): k for k, i in enumerate(avatar.frame_indices)}
    kept = list(range(0, len(truth), args.keep_out))
    frames = kept[:: max(1, len(kept) // args.eval_frames)][: args.eval_frames]

    def tracked(index: int):
        row = int(np.flatnonzero(track.frame_indices == index)[0])
        return (torch.as_tensor(track.poses[row], dtype=torch.float32),
                torch.as_tensor(track.trans[row], dtype=torch.float32))

    rows: dict[str, list[tuple[float, float]]] = {}

    def record(name: str, predicted: np.ndarray, image: np.ndarray, mask: np.ndarray, eroded: np.ndarray) -> None:
        rows.setdefault(name, []).append((masked_psnr(predicted, image, mask), masked_psnr(predicted, image, eroded)))

    with MkvReader(recording) as reader:
        calibration = reader.calibration
        for index in frames:
            image = reader.frame(index).color.astype(np.float64)
            shaded, mask = _true_render(truth, index, calibration, shaded=True)
            eroded = ndimage.binary_erosion(mask, iterations=2)
            record("truth shaded", shaded, image, mask, eroded)
            albedo = _true_render(truth, index, calibration, shaded=False)[0]
            record("truth albedo", albedo, image, mask, eroded)
            if light is not None:
                relit = albedo * _true_light(truth, index, calibration, light)[..., None]
                record("truth x bake light", relit, image, mask, eroded)
                record("same, 1 px off", np.roll(relit, 1, axis=1), image, mask, eroded)
            pose, trans = avatar.frame_pose(trained[index]) if index in trained else tracked(index)
            ours = _avatar_render(avatar, rig, mesh, pose, trans, calibration, None)
            record("avatar", ours, image, mask, eroded)
            rows.setdefault("avatar shift", []).append((best_shift(ours, image, mask), best_shift(ours, image, eroded)))
            if light is not None:
                lit = _avatar_render(avatar, rig, mesh, pose, trans, calibration, light)
                record("avatar lit", lit, image, mask, eroded)
                shifted = (best_shift(lit, image, mask), best_shift(lit, image, eroded))
                rows.setdefault("avatar lit shift", []).append(shifted)
        for index in [i for i in frames if i in trained] or [int(avatar.frame_indices[len(trained) // 2])]:
            image = reader.frame(index).color.astype(np.float64)
            mask = _true_render(truth, index, calibration, shaded=False)[1]
            eroded = ndimage.binary_erosion(mask, iterations=2)
            pose, trans = avatar.frame_pose(trained[index])
            rendered = _avatar_render(avatar, rig, mesh, pose, trans, calibration, light)
            record("avatar fitted", rendered, image, mask, eroded)
            pose, trans = tracked(index)
            rendered = _avatar_render(avatar, rig, mesh, pose, trans, calibration, light)
            record("avatar tracked", rendered, image, mask, eroded)
    print(f"frames {frames}; shape-training frames among them: {[i for i in frames if i in trained]}")
    print(f"{'render':<16} {'PSNR dB':>8} {'eroded 2px':>10} {'frames':>6}")
    for name, values in rows.items():
        values = np.asarray(values)
        print(f"{name:<16} {values[:, 0].mean():>8.1f} {values[:, 1].mean():>10.1f} {len(values):>6d}")


if __name__ == "__main__":
    main()
