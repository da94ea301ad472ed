"""The avatar's colour: a texture atlas baked from the recording's colour frames.

After the shape fit, the canonical mesh (canonical frame of :mod:`core.body.skeleton`: metres,
y up, facing +z) is unwrapped by xatlas into a UV atlas. Every texel is a point on that
surface; for each training frame the avatar's own skinned mesh in that frame's optimised
pose (depth-camera frame) carries it into the colour camera (the recording's calibration:
depth → colour extrinsics, then Brown–Conrady distortion), where it takes the colour
image's value by bilinear interpolation when it passes a depth test against the posed
mesh's z-buffer in that camera. Why this method and not a colour network: ``docs/appearance.md``.

Per sample weight: ``cos(view angle)`` times a ramp with the distance from the posed mesh's
silhouette in the image (pixels near the edge see the background or the other side).
The recording's light (one per recording, fixed to the camera) is fitted and divided out, so
the texture is albedo; per texel the samples are blended by an iteratively reweighted (Cauchy)
mean, which drops background bleed and outliers; between the reweighting passes a per-frame RGB
gain is solved against the running consensus, which removes the camera's auto-exposure and white
balance drift (the gather, the light and the blend: :mod:`core.export.appearance_bake`). Texels no frame saw
(soles, under the arms) are filled by harmonic diffusion
of the seen colour over the mesh; the charts are then padded (dilated) so that bilinear
lookups and mipmaps do not pull background into the seams.

Units: colours 0..255 (8-bit sRGB levels as the camera gives them), pixels of the colour
image, texels of the atlas (``v`` up as glTF and OBJ expect: row 0 of the PNG is ``v = 1``).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import numpy as np
import open3d as o3d
import torch
from scipy import ndimage

from capture.calibration import Calibration
from core.export.appearance_bake import blend_lit, fill_unseen, frame_gather, pad_charts
from core.files import write_atomic

TEXTURE_FILE = "texture.png"
ATLAS_FILE = "appearance.npz"
ATLAS_VERSION = 1

Progress = Callable[[int, int], None]


class AppearanceError(Exception):
    """A texture that cannot be made or used; the message is one sentence for the user."""


@dataclasses.dataclass(frozen=True)
class AppearanceConfig:
    """How the texture is baked."""

    texture_size: int = 2048
    """Side of the written texture (texels); a power of two for mipmaps."""
    bake_size: int = 1024
    """Side of the atlas the samples are gathered at, then upsampled to ``texture_size``: at
    1024 a texel is ~1.5 mm of body surface, finer than a 720p colour pixel at 2 m (~3.5 mm)."""
    max_frames: int = 100
    """Training frames used at most (evenly spread)."""
    atlas_faces: int = 20000
    """The canonical mesh is simplified (quadric decimation) to this many triangles before
    unwrapping: xatlas takes ~15 s on 20k triangles and minutes on the 270k of a 256³ mesh,
    and the texture, not the triangles, carries the detail of the colour."""
    depth_tolerance_m: float = 0.015
    """A texel is visible in a frame when it lies at most this far behind the z-buffer."""
    min_cos: float = 0.2
    """Texels seen more obliquely than this (cosine of the view angle) take no sample."""
    edge_ramp_px: float = 6.0
    """Weights rise from 0 at the silhouette to 1 at this many colour pixels inside it."""
    robust_scale: float = 18.0
    """Cauchy scale (levels) of the reweighted mean: residuals well beyond it count little."""
    iterations: int = 3
    """Reweighting passes (each also re-solves the per-frame gains and the light)."""
    remove_light: bool = True
    """Fit the recording's light (spherical harmonics on the posed normals) and divide it out, so
    that the texture is albedo rather than the mean shaded colour."""
    padding_px: int = 8
    """Chart padding of the written texture (texels at ``texture_size``)."""


@dataclasses.dataclass
class TexturedMesh:
    """A mesh with its atlas: ``vertices`` (V, 3) float32 canonical metres, ``faces`` (F, 3) int64;
    the atlas splits vertices along seams: ``uv_vertex`` (U,) the mesh vertex of each atlas vertex,
    ``uv`` (U, 2) float32 in 0..1 (v up), ``uv_faces`` (F, 3) atlas vertex ids of each face.
    ``texture`` (T, T, 3) uint8, row 0 at v = 1."""

    vertices: np.ndarray
    faces: np.ndarray
    uv_vertex: np.ndarray
    uv: np.ndarray
    uv_faces: np.ndarray
    texture: np.ndarray | None = None

    def vertex_colors(self) -> np.ndarray:
        """(V, 3) uint8 colour of each mesh vertex (the texture at its atlas copies, averaged)."""
        if self.texture is None:
            raise AppearanceError("This mesh has no texture yet.")
        size = self.texture.shape[0]
        columns = np.clip(self.uv[:, 0] * size - 0.5, 0, size - 1)
        rows = np.clip((1.0 - self.uv[:, 1]) * size - 0.5, 0, size - 1)
        samples = np.stack([ndimage.map_coordinates(self.texture[..., c].astype(np.float32), [rows, columns], order=1)
                            for c in range(3)], axis=1)
        sums = np.zeros((len(self.vertices), 3))
        np.add.at(sums, self.uv_vertex, samples)
        counts = np.bincount(self.uv_vertex, minlength=len(self.vertices))[:, None]
        return np.clip(np.rint(sums / np.maximum(counts, 1)), 0, 255).astype(np.uint8)


def display_mesh(mesh: TexturedMesh, levels: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The textured mesh for a vertex-coloured viewer: split along the seams, each triangle cut
    into 4^``levels`` (midpoints, UVs with them), and the texture sampled at every vertex, so
    that prints and the face stay legible where the 20k-triangle mesh's own vertices (~1 cm
    apart) would blur them. Returns vertices (N, 3) float32 canonical metres, faces (M, 3)
    int64 and colours (N, 3) uint8."""
    import trimesh

    data = np.concatenate([mesh.vertices[mesh.uv_vertex], mesh.uv], axis=1)
    faces = mesh.uv_faces
    for _ in range(levels):
        data, faces = trimesh.remesh.subdivide(data, faces)
    finer = TexturedMesh(data[:, :3].astype(np.float32), faces, np.arange(len(data)), data[:, 3:].astype(np.float32),
                         faces, mesh.texture)
    return finer.vertices, faces, finer.vertex_colors()


@dataclasses.dataclass
class BakeReport:
    """What a bake did: frames used, texels seen / filled, the per-frame gains (N, 3), seconds."""

    frames: int
    texels_seen: int
    texels_filled: int
    gains: np.ndarray
    seconds: float
    light: np.ndarray | None = None
    """(9,) the recording's light divided out of the texture (:mod:`core.export.appearance_bake`), None when not."""


# ---------------------------------------------------------------------------- the atlas
def simplified(vertices: np.ndarray, faces: np.ndarray, target_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """The mesh decimated to about ``target_faces`` triangles (Open3D's quadric decimation),
    unchanged when it has fewer; vertices (V, 3) float32, faces (F, 3) int64."""
    if len(faces) <= target_faces:
        return np.asarray(vertices, np.float32), np.asarray(faces, np.int64)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
                                     o3d.utility.Vector3iVector(np.asarray(faces, np.int32)))
    if len(faces) > 4 * target_faces:
        # Vertex clustering first (linear time) to ~5× the target, then the quadric decimation,
        # which on a 270k-triangle mesh is ~2.5× faster so.
        mesh = mesh.simplify_vertex_clustering(0.6 * np.sqrt(mesh.get_surface_area() / target_faces))
    mesh = mesh.simplify_quadric_decimation(int(target_faces))
    mesh.remove_degenerate_triangles()
    mesh.remove_unreferenced_vertices()
    return np.asarray(mesh.vertices, np.float32), np.asarray(mesh.triangles, np.int64)


def unwrap(vertices: np.ndarray, faces: np.ndarray, size: int = 1024) -> TexturedMesh:
    """UV atlas of a mesh by xatlas, packed for a ``size``² texture with a few texels between
    charts (packed at ≤ 512 texels, which is ~4× faster than at 1024 and gives the same layout
    up to the padding's width)."""
    import xatlas

    atlas = xatlas.Atlas()
    atlas.add_mesh(np.ascontiguousarray(vertices, np.float32), np.ascontiguousarray(faces, np.uint32))
    pack = xatlas.PackOptions()
    pack.resolution = int(min(size, 512))
    pack.padding = 2
    pack.bilinear = True
    pack.blockAlign = True
    chart = xatlas.ChartOptions()
    chart.max_cost = 8.0
    atlas.generate(chart, pack)
    vmapping, indices, uvs = atlas[0]
    return TexturedMesh(np.asarray(vertices, np.float32), np.asarray(faces, np.int64), vmapping.astype(np.int64),
                        uvs.astype(np.float32), indices.astype(np.int64))


@dataclasses.dataclass
class _Texels:
    """The texels covered by the atlas at one size: ``rows``/``cols`` (T,), the mesh ``face``
    (T,) each lies in, its ``barycentric`` (T, 3) weights of the face's corners."""

    size: int
    rows: np.ndarray
    cols: np.ndarray
    face: np.ndarray
    barycentric: np.ndarray


def rasterize_atlas(mesh: TexturedMesh, size: int) -> _Texels:
    """Which face, at which barycentric point, lies under each texel centre of a ``size``² atlas
    (an orthographic raycast of the flat UV layout, exact and vectorised)."""
    flat = np.concatenate([mesh.uv * size, np.zeros((len(mesh.uv), 1), np.float32)], axis=1)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(flat.astype(np.float32)), o3d.core.Tensor(mesh.uv_faces.astype(np.uint32)))  # type: ignore[call-overload]  # open3d's stubs demand dtype and device
    cols, rows_up = np.meshgrid(np.arange(size, dtype=np.float32) + 0.5, np.arange(size, dtype=np.float32) + 0.5)
    rays = np.zeros((size, size, 6), np.float32)
    rays[..., 0], rays[..., 1], rays[..., 2], rays[..., 5] = cols, rows_up, 1.0, -1.0
    hits = scene.cast_rays(o3d.core.Tensor(rays))  # type: ignore[call-overload]  # open3d's stubs demand dtype and device
    face = hits["primitive_ids"].numpy().astype(np.int64)
    hit = np.isfinite(hits["t_hit"].numpy())
    uv = hits["primitive_uvs"].numpy()[hit]
    v_index, u_index = np.nonzero(hit)
    barycentric = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1).astype(np.float32)
    # Image row 0 is v = 1: the raycast's row index counts v upwards.
    return _Texels(size, size - 1 - v_index, u_index, face[hit], barycentric)


# ---------------------------------------------------------------------------- one frame
@dataclasses.dataclass
class FrameView:
    """One colour frame to bake from: ``image`` (H, W, 3) uint8 RGB, and the avatar's posed mesh
    ``vertices`` (V, 3) in the recording's depth-camera frame (metres), the mesh's vertex order."""

    image: np.ndarray
    vertices: np.ndarray


# ---------------------------------------------------------------------------- the whole bake
def bake_texture(mesh: TexturedMesh, views: Iterable[FrameView], calibration: Calibration, num_views: int,
                 config: AppearanceConfig = AppearanceConfig(), progress: Progress | None = None,
                 should_stop: Callable[[], bool] | None = None) -> tuple[TexturedMesh, BakeReport] | None:
    """Bake ``mesh``'s texture (``config.texture_size``²) from ``num_views`` frames; None when stopped.

    ``progress(done, total)`` after each frame (total = ``num_views`` + 1 for the blend)."""
    started = time.perf_counter()
    stopped = should_stop or (lambda: False)
    texels = rasterize_atlas(mesh, config.bake_size)
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, int, np.ndarray]] = []
    for k, view in enumerate(views):
        if stopped():
            return None
        index, colour, weight, normal = frame_gather(view, mesh, texels, calibration, config)
        parts.append((index.astype(np.int32), colour.astype(np.float32), weight, k, normal))
        if progress is not None:
            progress(k + 1, num_views + 1)
    if not parts:
        raise AppearanceError("No colour frame could be used to colour the avatar.")
    if not any(part[0].size for part in parts):  # the surface is in no frame's view: not its recording
        raise AppearanceError("No colour frame sees the avatar, so it cannot be coloured: give the recording "
                              "it was fitted on.")
    index, colour, weight, frame, stacked_normals = _stack_samples(parts)
    del parts
    normals = stacked_normals if config.remove_light else None
    del stacked_normals
    blended, total, gains, light = blend_lit(index, colour, weight, frame, len(texels.face),
                                             max(num_views, int(frame.max()) + 1), config, normals)
    del index, colour, weight, frame, normals
    filled, unseen = fill_unseen(mesh, texels, blended, total)
    texture = _texture_image(texels, filled, config)
    if progress is not None:
        progress(num_views + 1, num_views + 1)
    report = BakeReport(len(gains), int((~unseen).sum()), int(unseen.sum()), gains, time.perf_counter() - started,
                        light)
    return dataclasses.replace(mesh, texture=texture), report


def _stack_samples(parts: list) -> tuple[np.ndarray, ...]:
    """The frames' samples in one array each (index, colour, weight, frame, normal), filled part
    by part and freeing each part as it is copied, so that the samples are never held twice."""
    total = sum(len(part[0]) for part in parts)
    index, frame = np.empty(total, np.int32), np.empty(total, np.int32)
    colour, weight = np.empty((total, 3), np.float32), np.empty(total, np.float32)
    normal = np.empty((total, 3), np.float16)
    start = 0
    for k in range(len(parts)):
        part_index, part_colour, part_weight, number, part_normal = parts[k]
        end = start + len(part_index)
        index[start:end], colour[start:end], weight[start:end] = part_index, part_colour, part_weight
        frame[start:end], normal[start:end] = number, part_normal
        parts[k], start = None, end
    return index, colour, weight, frame, normal


def _texture_image(texels: _Texels, colour: np.ndarray, config: AppearanceConfig) -> np.ndarray:
    """The baked texels as a padded ``texture_size``² uint8 image (bilinear upsampling of the bake grid)."""
    small = np.zeros((texels.size, texels.size, 3), np.float32)
    covered = np.zeros((texels.size, texels.size), bool)
    small[texels.rows, texels.cols] = colour
    covered[texels.rows, texels.cols] = True
    factor = config.texture_size / texels.size
    small = pad_charts(small, covered, max(2, int(np.ceil(config.padding_px / factor))))
    if factor != 1:
        small = np.stack([ndimage.zoom(small[..., c], factor, order=1, grid_mode=True, mode="nearest")
                          for c in range(3)], axis=-1)
    return np.clip(np.rint(small), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------- files
def save_appearance(folder: str | Path, mesh: TexturedMesh, report: BakeReport | None = None) -> None:
    """Write ``folder/texture.png`` and ``folder/appearance.npz`` (mesh, atlas), each atomically."""
    from PIL import Image

    folder = Path(folder)
    if mesh.texture is None:
        raise AppearanceError("There is no texture to save.")
    image = Image.fromarray(mesh.texture)
    write_atomic(folder / TEXTURE_FILE, lambda file: image.save(file, format="PNG", optimize=False))
    extra = {} if report is None else {"gains": report.gains, "texels_seen": report.texels_seen,
                                       "texels_filled": report.texels_filled}
    if report is not None and report.light is not None:
        extra["light"] = report.light
    write_atomic(folder / ATLAS_FILE, lambda file: np.savez(
        file, version=ATLAS_VERSION, vertices=mesh.vertices, faces=mesh.faces, uv_vertex=mesh.uv_vertex,
        uv=mesh.uv, uv_faces=mesh.uv_faces, **extra))  # type: ignore[arg-type]  # numpy's stub: allow_pickle


def has_appearance(folder: str | Path, incomplete_is_error: bool = False) -> bool:
    """Whether the avatar in ``folder`` has its colour (:data:`TEXTURE_FILE` and :data:`ATLAS_FILE`).
    With ``incomplete_is_error``, one of the two alone (a deleted texture, a bake cut short) is an
    AppearanceError saying what to do, rather than a grey avatar."""
    folder = Path(folder)
    texture, atlas = folder / TEXTURE_FILE, folder / ATLAS_FILE
    if incomplete_is_error and texture.is_file() != atlas.is_file():
        there, missing = (texture, atlas) if texture.is_file() else (atlas, texture)
        raise AppearanceError(f"The colour of the avatar in {folder} is incomplete ({missing.name} is missing): run "
                              f"`pina-studio texture {folder}` to bake it again, or delete {there} for a grey avatar.")
    return texture.is_file() and atlas.is_file()


def load_appearance(folder: str | Path) -> TexturedMesh:
    """The textured canonical mesh of an avatar folder, or AppearanceError with one sentence."""
    from PIL import Image

    folder = Path(folder)
    if not has_appearance(folder):
        raise AppearanceError(f"The avatar in {folder} has no colour yet (it was fitted before textures, or with "
                              f"--no-texture): run `pina-studio texture {folder}` to colour it.")
    try:
        with np.load(folder / ATLAS_FILE) as data:
            if int(data["version"]) != ATLAS_VERSION:
                raise AppearanceError(
                    f"{folder / ATLAS_FILE} is from another version: run `pina-studio texture {folder}`.")
            mesh = TexturedMesh(data["vertices"], data["faces"], data["uv_vertex"], data["uv"], data["uv_faces"])
        texture = np.asarray(Image.open(folder / TEXTURE_FILE).convert("RGB"))
    except AppearanceError:
        raise
    except Exception as error:
        raise AppearanceError(f"The texture of {folder} is damaged ({type(error).__name__}): "
                              f"run `pina-studio texture {folder}` to bake it again.") from None
    if texture.shape[0] != texture.shape[1]:
        raise AppearanceError(f"{folder / TEXTURE_FILE} is not square: run `pina-studio texture {folder}` again.")
    mesh.texture = texture
    return mesh


def colors_for_points(mesh: TexturedMesh, points: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 colours of canonical ``points`` (N, 3) from the nearest point of the textured
    mesh (for meshes extracted at another resolution than the textured one)."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),  # type: ignore[call-overload]  # open3d's stubs demand dtype and device
                        o3d.core.Tensor(mesh.faces.astype(np.uint32)))  # type: ignore[call-overload]  # open3d's stubs demand dtype and device
    closest = scene.compute_closest_points(o3d.core.Tensor(np.asarray(points, np.float32)))  # type: ignore[call-overload]  # open3d's stubs demand dtype and device
    face = closest["primitive_ids"].numpy().astype(np.int64)
    uv = closest["primitive_uvs"].numpy()
    bary = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
    return sample_texture(mesh, face, bary)


def sample_texture(mesh: TexturedMesh, face: np.ndarray, barycentric: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 texture colour at points given by mesh ``face`` (N,) and ``barycentric`` (N, 3)."""
    assert mesh.texture is not None  # its callers pass a loaded, textured mesh
    return _texture_at(mesh.texture, np.einsum("nk,nkd->nd", barycentric, mesh.uv[mesh.uv_faces[face]]))


def _texture_at(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 bilinear lookup of a (T, T, 3) texture at ``uv`` (N, 2), v up."""
    size = texture.shape[0]
    rows, columns = (1.0 - uv[:, 1]) * size - 0.5, uv[:, 0] * size - 0.5
    return np.stack([ndimage.map_coordinates(texture[..., c], [rows, columns], order=1, mode="nearest")
                     for c in range(3)], axis=1).astype(np.uint8)


def posed_colors(rig, transforms: torch.Tensor, points: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 colours of ``points`` (N, 3) of a mesh in a pose, from the nearest point of the
    textured rig (:func:`textured_rig`) skinned by that pose's ``transforms`` (1, 24, 4, 4): how
    an exact-mode mesh, meshed anew in posed space, takes the texture's colour."""
    from core.avatar.rig import skin

    with torch.no_grad():
        posed = skin(rig, transforms)[0].cpu().numpy().astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(posed), o3d.core.Tensor(np.asarray(rig.faces, np.uint32)))  # type: ignore[call-overload]  # open3d's stubs demand dtype and device
    closest = scene.compute_closest_points(o3d.core.Tensor(np.asarray(points, np.float32)))  # type: ignore[call-overload]  # open3d's stubs demand dtype and device
    face = closest["primitive_ids"].numpy().astype(np.int64)
    uv = closest["primitive_uvs"].numpy()
    bary = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
    return _texture_at(rig.texture, np.einsum("nk,nkd->nd", bary, rig.uv[rig.faces[face]]))


# ---------------------------------------------------------------------------- an avatar's texture
def training_views(avatar, frames: np.ndarray, mesh: TexturedMesh, recording: str | Path) -> Iterable[FrameView]:
    """The colour frame and the avatar's skinned mesh (depth-camera frame) of each training
    frame ``k`` in ``frames`` (rows of ``avatar.frame_indices``, ascending), read by index."""
    poses, trans = avatar.model.poses(torch.as_tensor(frames, device=avatar.device))
    return posed_views(avatar, mesh, recording, avatar.frame_indices[frames], poses.detach(), trans.detach())


def posed_views(avatar, mesh: TexturedMesh, recording: str | Path, indices: np.ndarray,
                poses: torch.Tensor | np.ndarray, trans: torch.Tensor | np.ndarray) -> Iterator[FrameView]:
    """The colour frame of each recording frame in ``indices`` (ascending; only those are decoded)
    and ``mesh`` skinned by the avatar's rig into that frame's pose (``poses`` (N, 24, 3) axis-angle,
    ``trans`` (N, 3) metres, depth-camera frame); frames without colour are left out."""
    import trimesh

    from capture.source import open_recording
    from core.avatar.rig import pose_transforms, rig_avatar, skin

    rig = rig_avatar(avatar, mesh=trimesh.Trimesh(mesh.vertices, mesh.faces, process=False))
    transforms = pose_transforms(avatar, poses, trans)
    with open_recording(recording) as reader:
        for row, index in enumerate(indices):
            frame = reader.frame(int(index))
            if frame.color is None:
                continue
            with torch.no_grad():
                vertices = skin(rig, transforms[row : row + 1])[0].cpu().numpy()
            yield FrameView(frame.color, vertices.astype(np.float64))


def texture_avatar(avatar, folder: str | Path, recording: str | Path, config: AppearanceConfig = AppearanceConfig(),
                   *, exclude: Iterable[int] = (), mesh_resolution: int = 256, progress: Progress | None = None,
                   should_stop: Callable[[], bool] | None = None) -> BakeReport | None:
    """Bake and save the texture of the avatar in ``folder`` from ``recording``'s colour frames.

    Uses the avatar's training frames (at most ``config.max_frames``, evenly spread), without
    the recording frames in ``exclude`` (e.g. kept out for evaluation); the canonical mesh is
    ``folder/canonical.ply`` when it is there, else meshed at ``mesh_resolution``. None when stopped.
    """
    import trimesh

    from capture.frames import CaptureError
    from capture.source import open_recording

    try:
        with open_recording(recording) as reader:
            calibration, colour_mode = reader.calibration, reader.color_mode
    except CaptureError as error:
        raise AppearanceError(str(error)) from None
    if colour_mode is None:
        raise AppearanceError(f"{recording} has no colour track, so the avatar cannot be coloured; "
                              "its shape is unaffected (record with colour to get a texture).")
    folder = Path(folder)
    canonical = folder / "canonical.ply"
    shape = trimesh.load(canonical, process=False) if canonical.is_file() else avatar.canonical_mesh(mesh_resolution)
    vertices, faces = simplified(np.asarray(shape.vertices), np.asarray(shape.faces), config.atlas_faces)  # type: ignore[union-attr]  # a .ply loads as a Trimesh
    mesh = unwrap(vertices, faces, config.bake_size)
    excluded = {int(i) for i in exclude}
    rows = np.array([k for k, index in enumerate(avatar.frame_indices) if int(index) not in excluded], np.int64)
    if rows.size == 0:
        raise AppearanceError("No training frame is left to colour the avatar from.")
    rows = rows[np.unique(np.linspace(0, len(rows) - 1, min(config.max_frames, len(rows))).round().astype(int))]
    views = training_views(avatar, rows, mesh, recording)
    result = bake_texture(mesh, views, calibration, len(rows), config, progress, should_stop)
    if result is None:
        return None
    textured, report = result
    save_appearance(folder, textured, report)
    return report


def textured_rig(avatar, folder: str | Path):
    """The avatar's :class:`core.avatar.rig.Rig` on its textured canonical mesh, split along the atlas
    seams, with ``uv`` and ``texture``: what the glTF export and fast animation use in colour.
    Raises AppearanceError (one sentence) when the avatar has no texture."""
    import trimesh

    from core.avatar.rig import rig_avatar

    mesh = load_appearance(folder)
    rig = rig_avatar(avatar, mesh=trimesh.Trimesh(mesh.vertices, mesh.faces, process=False))
    split = mesh.uv_vertex
    return dataclasses.replace(rig, vertices=rig.vertices[split], faces=mesh.uv_faces, normals=rig.normals[split],
                               joints=rig.joints[split], weights=rig.weights[split], uv=mesh.uv, texture=mesh.texture)


def texture_jpeg(texture: np.ndarray, quality: int = 90) -> bytes:
    """The texture as JPEG bytes (a 2048² body texture: ~1–3 MB, inside glTF's budget)."""
    import io

    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(texture).save(buffer, format="JPEG", quality=quality)
    return buffer.getvalue()


def write_textured_mesh(mesh: TexturedMesh, path: str | Path, vertices: np.ndarray | None = None) -> list[Path]:
    """Write the textured mesh: ``.ply`` with per-vertex RGB, or ``.obj`` + ``.mtl`` + ``.png``
    (UVs, ``map_Kd``) beside it; ``vertices`` (V, 3) replace the canonical ones (a posed
    frame). Each file is written under a temporary name and renamed. Returns the paths."""
    import trimesh
    from PIL import Image

    path = Path(path)
    vertices = mesh.vertices if vertices is None else np.asarray(vertices, np.float32)
    if path.suffix.lower() == ".ply":
        colours = np.concatenate([mesh.vertex_colors(), np.full((len(vertices), 1), 255, np.uint8)], axis=1)
        shape = trimesh.Trimesh(vertices, mesh.faces, vertex_colors=colours, process=False)
        write_atomic(path, lambda file: shape.export(file_obj=file, file_type="ply"))
        return [path]
    mtl, png = path.with_suffix(".mtl"), path.with_suffix(".png")
    assert mesh.texture is not None  # callers pass a loaded (textured) mesh
    image = Image.fromarray(mesh.texture)
    write_atomic(png, lambda file: image.save(file, format="PNG"))
    material = f"newmtl albedo\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nillum 1\nmap_Kd {png.name}\n"
    write_atomic(mtl, lambda file: file.write(material.encode()))
    write_atomic(path, lambda file: file.write(_obj_text(vertices[mesh.uv_vertex], mesh.uv, mesh.uv_faces, mtl.name)))
    return [path, mtl, png]


def _obj_text(vertices: np.ndarray, uv: np.ndarray, faces: np.ndarray, mtl_name: str) -> bytes:
    """Wavefront OBJ text of atlas-split vertices with their UVs (one ``vt`` per ``v``)."""
    lines = [f"mtllib {mtl_name}", "usemtl albedo"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in uv]
    lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in faces + 1]
    return ("\n".join(lines) + "\n").encode()
