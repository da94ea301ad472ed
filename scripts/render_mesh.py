"""Render meshes to PNG (front, side, back) with Open3D's offscreen legacy renderer, to look at them.

    .venv/bin/python scripts/render_mesh.py mesh.ply [more.ply ...] --out views.png
"""

from __future__ import annotations

import argparse

import numpy as np
import open3d as o3d
from PIL import Image


def render_views(path: str, size: int = 360, angles=(0, 90, 180)) -> np.ndarray:
    """(size, size * len(angles), 3) uint8: the mesh lit and seen from several sides."""
    mesh = o3d.io.read_triangle_mesh(path)
    mesh.compute_vertex_normals()
    if not mesh.has_vertex_colors():  # a coloured PLY (`pina-studio mesh` of a textured avatar) keeps its colours
        mesh.paint_uniform_color([0.75, 0.75, 0.78])
    views = []
    vis = o3d.visualization.Visualizer()
    if not vis.create_window(width=size, height=size, visible=False):
        raise SystemExit("no OpenGL/EGL: cannot render")
    vis.add_geometry(mesh)
    for angle in angles:
        control = vis.get_view_control()
        centre = mesh.get_center()
        direction = np.array([np.sin(np.radians(angle)), 0.0, np.cos(np.radians(angle))])
        up = np.array([0.0, 1.0, 0.0]) if abs(mesh.get_axis_aligned_bounding_box().get_extent()[1]) > 0.5 else None
        up = up if up is not None else np.array([0.0, -1.0, 0.0])
        control.set_lookat(centre)
        control.set_front(direction)
        control.set_up(up)
        control.set_zoom(0.8)
        vis.poll_events()
        vis.update_renderer()
        views.append((np.asarray(vis.capture_screen_float_buffer(True)) * 255).astype(np.uint8))
    vis.destroy_window()
    return np.concatenate(views, axis=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("meshes", nargs="+")
    parser.add_argument("--out", required=True)
    parser.add_argument("--size", type=int, default=360)
    args = parser.parse_args()
    Image.fromarray(np.concatenate([render_views(m, args.size) for m in args.meshes], axis=0)).save(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
