"""Benchmark the avatar's colour (core.export.appearance) on printed synthetic captures; prints figures.

For each subject a printed capture of the capture routine (``synth --printed``: stripes,
checkers, logo, face; exposure and white-balance drift; sensor noise) is rendered and fitted
once (cached under ``--cache``), then the texture is baked from the training frames with
every ``--keep-out``-th recording frame left out, in a fresh process (its time and peak
memory are the bake's alone). Printed per subject:

* **albedo error**: the texture at the avatar's surface (its texels, skinned into a frontal
  and a back training frame) against the ground-truth albedo of the nearest point of that
  frame's true surface (within 1.5 cm), mean absolute in 0..255 after one least-squares
  gain per channel (the bake cannot know the light's strength or the camera's mean gain);
* **edge width**: the 10–90 % width (cm) of the stripes' edges on the avatar, measured on
  the luminance profile of the striped region against the true surface's rest height
  (folded over the stripe period, 2 mm bins, over the front of the torso);
* **PSNR / SSIM** on the kept-out frames: the textured avatar skinned into the frame's pose
  (the avatar's own where the frame trained the shape, else the tracked pose) and rendered
  into the colour camera, against the captured frame, inside the true person's mask (one
  per-channel gain per frame, as for the albedo: the frame's exposure is not known to the bake),
  twice: the albedo texture alone, and "lit", times the recording's light that the bake fitted
  on the training frames (:mod:`core.export.appearance_bake`; nothing is fitted to the kept-out frame
  but the gain);
* bake time (wall and CPU seconds of the bake's process) and peak memory.

    .venv/bin/python bench/appearance_bench.py --subjects trousers --preset fast
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def capture_and_fit(subject: str, preset: str, frames: int, cache: Path) -> tuple[Path, Path]:
    """The printed capture and its fitted avatar (``--no-texture``), made once and cached."""
    from capture.synthetic import write_synthetic_capture
    from core.pipeline import fit_recording

    folder = cache / f"{subject}_{frames}"
    folder.mkdir(parents=True, exist_ok=True)
    recording, avatar = folder / "capture.mkv", folder / f"avatar_{preset}"
    if not (folder / "capture_gt" / "meta.json").is_file():
        write_synthetic_capture(recording, subject, "routine", num_frames=frames, textured=True)
    if not (avatar / "avatar.pt").is_file():
        fit_recording(recording, avatar, preset=preset, texture=None)
    return recording, avatar


def bake(avatar: Path, recording: Path, keep_out: int, size: int, max_frames: int) -> dict:
    """Bake in a child process (time, peak memory of that process), frames ≡ 0 mod keep_out left out."""
    code = f"""
import json, resource, time, sys
sys.path.insert(0, {str(ROOT)!r})
from core.export.appearance import AppearanceConfig, texture_avatar
from app.commands.common import load_avatar as _load_avatar
avatar = _load_avatar({str(avatar)!r}, "cpu")
out = [int(i) for i in avatar.frame_indices if int(i) % {keep_out} == 0]
start, cpu = time.perf_counter(), time.process_time()
report = texture_avatar(avatar, {str(avatar)!r}, {str(recording)!r},
                        AppearanceConfig(texture_size={size}, max_frames={max_frames}), exclude=out)
print(json.dumps({{"seconds": time.perf_counter() - start, "cpu_seconds": time.process_time() - cpu,
                  "frames": report.frames, "unwrap_and_bake": True,
                  "peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "filled": report.texels_filled,
                  "seen": report.texels_seen}}))
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if result.returncode != 0:
        raise SystemExit(result.stderr)
    return json.loads(result.stdout.strip().splitlines()[-1])


def _closest(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, ...]:
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    hit = scene.compute_closest_points(o3d.core.Tensor(points.astype(np.float32)))
    uv = hit["primitive_uvs"].numpy()
    bary = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
    distance = np.linalg.norm(hit["points"].numpy() - points, axis=1)
    return hit["primitive_ids"].numpy().astype(np.int64), bary, distance


def _gain_fit(predicted: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(N, 3) ``truth`` scaled per channel by the least-squares gain onto ``predicted``."""
    gain = (predicted * truth).sum(0) / np.maximum((truth * truth).sum(0), 1e-9)
    return truth * gain


def surface_metrics(avatar_dir: Path, recording: Path) -> tuple[float, float]:
    """(albedo MAE 0..255, stripe edge width cm) of the baked texture (see the module docstring)."""
    import trimesh

    from app.commands.common import load_avatar as _load_avatar
    from capture.synthetic import load_ground_truth
    from capture.textures import STRIPE_REGIONS
    from core.avatar.rig import pose_transforms, rig_avatar, skin
    from core.export.appearance import load_appearance, rasterize_atlas, sample_texture

    avatar = _load_avatar(avatar_dir, "cpu")
    mesh = load_appearance(avatar_dir)
    truth = load_ground_truth(recording)
    texels = rasterize_atlas(mesh, 512)
    colour = sample_texture(mesh, texels.face, texels.barycentric).astype(np.float64)
    rig = rig_avatar(avatar, mesh=trimesh.Trimesh(mesh.vertices, mesh.faces, process=False))
    errors, widths = [], []
    for k in (0, len(avatar.frame_indices) // 2):  # facing the camera, and half a turn later
        pose, trans = avatar.frame_pose(k)
        posed = skin(rig, pose_transforms(avatar, pose[None], trans[None]))[0].numpy()
        points = np.einsum("tk,tkd->td", texels.barycentric, posed[mesh.faces[texels.face]])
        frame = int(avatar.frame_indices[k])
        face, bary, distance = _closest(np.asarray(truth.vertices[frame]), truth.faces, points)
        corners = truth.faces[face]
        albedo = 255.0 * truth.appearance.albedo(corners, bary)
        near = distance < 0.015
        # Only the side the camera saw in this frame: texels whose true point faces it.
        seen = near & _facing(np.asarray(truth.vertices[frame]), truth.faces, face, points)
        errors.append(np.abs(colour[seen] - _gain_fit(colour[seen], albedo[seen])).mean())
        rest = np.einsum("nk,nkd->nd", bary, truth.appearance.coords[corners])
        region = truth.appearance.regions[corners[np.arange(len(face)), bary.argmax(1)]]
        for rid, bands in STRIPE_REGIONS.items():
            front = seen & (region == rid) & (np.abs(rest[:, 0]) < 0.12)
            if front.sum() > 500:
                widths += _edge_widths(rest[front, 1], colour[front] @ [0.299, 0.587, 0.114], bands)
    return float(np.mean(errors)), float(np.median(widths)) if widths else float("nan")


def _facing(vertices: np.ndarray, faces: np.ndarray, face: np.ndarray, points: np.ndarray) -> np.ndarray:
    corners = vertices[faces[face]]
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    return (normal * points).sum(1) < 0  # depth-camera frame: the camera is at the origin


def _edge_widths(y: np.ndarray, luminance: np.ndarray, bands) -> list[float]:
    """10–90 % widths (cm) of each band edge of a profile folded over the stripe period."""
    widths_m = np.array([w for w, _ in bands])
    period = widths_m.sum()
    phase = np.mod(y, period)
    bins = np.arange(0, period + 1e-9, 0.002)
    index = np.digitize(phase, bins) - 1
    profile = np.array([np.median(luminance[index == b]) if (index == b).sum() > 3 else np.nan
                        for b in range(len(bins) - 1)])
    centres = bins[:-1] + 0.001
    edges = np.cumsum(widths_m)[:-1]
    out = []
    for edge in edges:
        window = np.abs(centres - edge) < 0.012
        values, at = profile[window], centres[window]
        ok = np.isfinite(values)
        values, at = values[ok], at[ok]
        if len(values) < 6:
            continue
        low, high = np.percentile(values, 10), np.percentile(values, 90)
        if high - low < 25:
            continue  # two bands of similar brightness
        rising = values[-1] > values[0]
        values = values if rising else values[::-1]
        at = at if rising else at[::-1]
        t10 = np.interp(low + 0.1 * (high - low), np.maximum.accumulate(values), at)
        t90 = np.interp(low + 0.9 * (high - low), np.maximum.accumulate(values), at)
        out.append(abs(t90 - t10) * 100)
    return out


def image_metrics(avatar_dir: Path, recording: Path, keep_out: int, count: int) -> dict[str, tuple[float, float]]:
    """Mean masked PSNR (dB) and SSIM of the avatar rendered into kept-out colour frames: ``albedo``
    (the texture alone) and ``lit`` (times the light the bake fitted on the training frames)."""
    import trimesh
    from skimage.metrics import structural_similarity

    from app.commands.common import load_avatar as _load_avatar
    from capture.mkv_reader import MkvReader
    from capture.synthetic import load_ground_truth
    from core.avatar.rig import pose_transforms, rig_avatar, skin
    from core.export.appearance import load_appearance, sample_texture
    from core.export.appearance_bake import load_light, vertex_shading
    from core.tracking.pose_init import PoseTrack, poses_path

    avatar = _load_avatar(avatar_dir, "cpu")
    mesh = load_appearance(avatar_dir)
    truth = load_ground_truth(recording)
    track = PoseTrack.load(poses_path(recording))
    rig = rig_avatar(avatar, mesh=trimesh.Trimesh(mesh.vertices, mesh.faces, process=False))
    trained = {int(i): k for k, i in enumerate(avatar.frame_indices)}
    kept_out = list(range(0, len(truth), keep_out))
    frames = kept_out[:: max(1, len(kept_out) // count)][:count]
    light = load_light(avatar_dir)
    scores: dict[str, list[tuple[float, float]]] = {"albedo": [], "lit": []}
    with MkvReader(recording) as reader:
        calibration = reader.calibration
        for index in frames:
            if index in trained:
                pose, trans = avatar.frame_pose(trained[index])
            else:
                row = int(np.flatnonzero(track.frame_indices == index)[0])
                import torch
                pose, trans = (torch.as_tensor(track.poses[row], dtype=torch.float32),
                               torch.as_tensor(track.trans[row], dtype=torch.float32))
            posed = skin(rig, pose_transforms(avatar, pose[None], trans[None]))[0].numpy()
            image = reader.frame(index).color.astype(np.float64)
            _, mask = _render(np.asarray(truth.vertices[index], np.float64), None, calibration, None, faces=truth.faces)
            shade = vertex_shading(light, posed, mesh.faces, calibration)
            for name, vertex_shade in (("albedo", None), ("lit", shade)):
                rendered, hit = _render(posed, mesh, calibration, sample_texture, vertex_shade=vertex_shade)
                predicted = np.where(hit[..., None], rendered, 0.0)
                scores[name].append(_compare(predicted, image, mask, structural_similarity))
    return {name: tuple(np.mean(values, axis=0)) for name, values in scores.items()}


def _compare(predicted: np.ndarray, image: np.ndarray, mask: np.ndarray, structural_similarity) -> tuple[float, float]:
    """(PSNR dB, SSIM) of a render against the captured frame inside ``mask``, after one gain per channel."""
    gain = (image[mask] * predicted[mask]).sum(0) / np.maximum((predicted[mask] ** 2).sum(0), 1e-9)
    predicted = np.clip(predicted * gain, 0, 255)
    mse = ((predicted[mask] - image[mask]) ** 2).mean()
    rows, cols = np.nonzero(mask)
    box = slice(rows.min(), rows.max() + 1), slice(cols.min(), cols.max() + 1)
    _, full = structural_similarity(predicted[box], image[box], channel_axis=2, data_range=255, full=True)
    return float(10 * np.log10(255.0**2 / mse)), float(full.mean(axis=2)[mask[box]].mean())


def _render(vertices, mesh, calibration, sample_texture, faces=None, vertex_shade=None):
    """Raycast a depth-frame mesh into the colour camera (:func:`core.export.texture_render.raycast`):
    (H, W, 3) texture colour (times the per-vertex ``vertex_shade`` (V,) where given) and (H, W) hit mask."""
    from core.export.texture_render import raycast

    faces = mesh.faces if faces is None else faces
    colour_vertices = vertices @ calibration.depth_to_color_R.T + calibration.depth_to_color_t
    hits = raycast(colour_vertices, faces, calibration.color.ray_table)
    image = np.zeros(hits.hit.shape + (3,))
    if sample_texture is not None:
        image[hits.hit] = sample_texture(mesh, hits.face, hits.barycentric)
        if vertex_shade is not None:
            image[hits.hit] *= np.einsum("nk,nk->n", hits.barycentric, vertex_shade[mesh.faces[hits.face]])[:, None]
    return image, hits.hit


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--subjects", nargs="+", default=["skirt", "top", "trousers"])
    parser.add_argument("--preset", default="standard")
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--keep-out", type=int, default=10, help="every Nth recording frame is kept out of the texture")
    parser.add_argument("--size", type=int, default=2048)
    parser.add_argument("--max-frames", type=int, default=100)
    parser.add_argument("--eval-frames", type=int, default=6, help="kept-out frames rendered for PSNR/SSIM")
    parser.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "pina-studio" / "appearance_bench")
    args = parser.parse_args()
    print(f"{'subject':<10} {'albedo MAE':>10} {'edge cm':>8} {'PSNR dB':>8} {'SSIM':>6} {'PSNR lit':>8} "
          f"{'SSIM lit':>8} "
          f"{'frames':>6} {'bake s':>7} {'bake cpu s':>10} {'peak MiB':>8}")
    for subject in args.subjects:
        recording, avatar = capture_and_fit(subject, args.preset, args.frames, args.cache)
        baked = bake(avatar, recording, args.keep_out, args.size, args.max_frames)
        mae, edge = surface_metrics(avatar, recording)
        images = image_metrics(avatar, recording, args.keep_out, args.eval_frames)
        (psnr, ssim), (psnr_lit, ssim_lit) = images["albedo"], images["lit"]
        print(f"{subject:<10} {mae:>10.1f} {edge:>8.2f} {psnr:>8.1f} {ssim:>6.3f} {psnr_lit:>8.1f} {ssim_lit:>8.3f} "
              f"{baked['frames']:>6d} {baked['seconds']:>7.1f} {baked['cpu_seconds']:>10.1f} {baked['peak_mib']:>8.0f}",
              flush=True)


if __name__ == "__main__":
    main()
