"""Our own render of a textured mesh: an exact raycast (Open3D) through a camera's pixel rays,
each hit taking the texture's bilinear lookup at its UV (no light unless a per-vertex shade is
given). ``bench/appearance_bench.py`` scores the bake with it, and the viewer tests
(``tests/test_gltf.py``) compare three.js's and Blender's renders of an exported file with it.

Camera frame: x right, y down, z forward (OpenCV), metres; a ray table gives, per pixel, the
ray's direction ``(x / z, y / z)`` (NaN where a pixel has no ray, as a distorted lens's table).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import open3d as o3d

from core.export.appearance import TexturedMesh, sample_texture


@dataclasses.dataclass
class RayHits:
    """Where the rays met the mesh: ``hit`` (H, W) bool; per hit pixel, in row-major order, the
    ``face`` (N,) it met and the ``barycentric`` (N, 3) weights of that face's corners."""

    hit: np.ndarray
    face: np.ndarray
    barycentric: np.ndarray


def pinhole_ray_table(fov_y_deg: float, width: int, height: int) -> np.ndarray:
    """(H, W, 2) float32 ray table of an ideal pinhole camera, principal point at the image's
    centre, vertical field of view ``fov_y_deg`` (as three.js's and Blender's cameras)."""
    focal = 0.5 * height / np.tan(np.radians(fov_y_deg) / 2)
    cols, rows = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    return np.stack([(cols - width / 2) / focal, (rows - height / 2) / focal], axis=-1).astype(np.float32)


def raycast(vertices: np.ndarray, faces: np.ndarray, ray_table: np.ndarray) -> RayHits:
    """The first hit of every pixel's ray from the camera's centre on the mesh ``vertices`` (V, 3),
    camera frame, and ``faces`` (F, 3)."""
    directions = np.concatenate([np.nan_to_num(ray_table), np.ones(ray_table.shape[:2] + (1,), np.float32)], -1)
    rays = np.concatenate([np.zeros_like(directions), directions], -1).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),  # type: ignore[call-overload]  # open3d's stubs demand dtype and device
                        o3d.core.Tensor(np.asarray(faces, np.uint32)))  # type: ignore[call-overload]  # open3d's stubs demand dtype and device
    result = scene.cast_rays(o3d.core.Tensor(rays))  # type: ignore[call-overload]  # open3d's stubs demand dtype and device
    hit = np.isfinite(result["t_hit"].numpy()) & np.isfinite(ray_table).all(-1)
    uv = result["primitive_uvs"].numpy()[hit]
    barycentric = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
    return RayHits(hit, result["primitive_ids"].numpy()[hit].astype(np.int64), barycentric)


def render_texture(mesh: TexturedMesh, vertices: np.ndarray, ray_table: np.ndarray,
                   vertex_shade: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) float64 colour (0..255; 0 off the mesh) of ``mesh`` with its vertices at
    ``vertices`` (V, 3, camera frame), times the per-vertex ``vertex_shade`` (V,) where given,
    and the (H, W) hit mask."""
    hits = raycast(vertices, mesh.faces, ray_table)
    image = np.zeros(ray_table.shape[:2] + (3,))
    image[hits.hit] = sample_texture(mesh, hits.face, hits.barycentric)
    if vertex_shade is not None:
        image[hits.hit] *= np.einsum("nk,nk->n", hits.barycentric, vertex_shade[mesh.faces[hits.face]])[:, None]
    return image, hits.hit
