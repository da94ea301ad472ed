"""Texture baking (core.export.appearance, core.export.appearance_bake): projection, visibility, blending."""

from __future__ import annotations

import numpy as np
import pytest

from core.export.appearance import (
    AppearanceConfig,
    AppearanceError,
    FrameView,
    TexturedMesh,
    bake_texture,
    load_appearance,
    rasterize_atlas,
    save_appearance,
)
from core.export.appearance_bake import frame_samples, robust_blend


def _grid(x0: float, x1: float, y0: float, y1: float, z: float,
          n: int = 24) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A flat (n+1)² grid at depth z (depth-camera frame, facing the camera), faces wound towards it,
    and planar UVs (u along x, v up = −y)."""
    xs, ys = np.meshgrid(np.linspace(x0, x1, n + 1), np.linspace(y0, y1, n + 1))
    vertices = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, z)], axis=1)
    ids = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = ids[:-1, :-1].ravel(), ids[:-1, 1:].ravel(), ids[1:, :-1].ravel(), ids[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])
    uv = np.stack([(xs.ravel() - x0) / (x1 - x0), 1.0 - (ys.ravel() - y0) / (y1 - y0)], axis=1)
    return vertices, faces, uv


def _plane_mesh(vertices, faces, uv) -> TexturedMesh:
    # Inset the UVs so that every chart texel centre is inside.
    uv = 0.02 + 0.96 * uv
    return TexturedMesh(vertices.astype(np.float32), faces.astype(np.int64), np.arange(len(vertices)),
                        uv.astype(np.float32), faces.astype(np.int64))


def _colour_of(points: np.ndarray) -> np.ndarray:
    """A known albedo on the plane (levels): a horizontal ramp in red, a vertical one in green, blue 4 cm bands."""
    red = 40 + 400 * (points[:, 0] + 0.25)
    green = 40 + 300 * (points[:, 1] + 0.3)
    blue = np.where(np.floor(points[:, 0] / 0.04) % 2 == 0, 60.0, 200.0)
    return np.clip(np.stack([red, green, blue], axis=1), 0, 255)


def _image_of_plane(calibration, z_depth: float, colour=_colour_of) -> np.ndarray:
    """The colour image of the plane z = z_depth (depth frame) through the colour camera's lens model:
    each pixel's undistorted ray is intersected with the plane (in the depth frame) and takes its colour."""
    table = calibration.color.ray_table.astype(np.float64)
    h, w = table.shape[:2]
    R, t = calibration.depth_to_color_R, calibration.depth_to_color_t
    directions = np.concatenate([np.nan_to_num(table), np.ones((h, w, 1))], axis=-1) @ R  # depth frame
    origin = -R.T @ t
    s = (z_depth - origin[2]) / directions[..., 2]
    points = origin + s[..., None] * directions
    return colour(points.reshape(-1, 3)).reshape(h, w, 3).round().astype(np.uint8)


@pytest.fixture(scope="module")
def real_calibration(kinect_recording):
    """The real Azure Kinect's calibration (its own colour intrinsics, Brown–Conrady distortion, extrinsics)."""
    from capture.mkv_reader import MkvReader

    with MkvReader(kinect_recording) as reader:
        return reader.calibration.with_modes("NFOV_UNBINNED", "MJPG_720P")


def test_a_coloured_plane_lands_on_the_right_texels(real_calibration):
    calibration = real_calibration
    assert calibration.color.has_distortion  # the real lens model, not a pinhole
    vertices, faces, uv = _grid(-0.25, 0.25, -0.3, 0.3, 1.5)
    mesh = _plane_mesh(vertices, faces, uv)
    image = _image_of_plane(calibration, 1.5)
    config = AppearanceConfig(texture_size=128, bake_size=128, padding_px=2)
    textured, report = bake_texture(mesh, [FrameView(image, vertices)], calibration, 1, config)
    texels = rasterize_atlas(textured, 128)
    points = np.einsum("tk,tkd->td", texels.barycentric, vertices[faces[texels.face]])
    expected = _colour_of(points)
    got = textured.texture[texels.rows, texels.cols].astype(float)
    # Away from the blue bands' edges (a texel straddles them) and the silhouette ramp.
    inner = (np.abs(points[:, 0]) < 0.2) & (np.abs(points[:, 1]) < 0.25)
    inner &= np.abs(points[:, 0] / 0.04 - np.round(points[:, 0] / 0.04)) > 0.15
    error = np.abs(got[inner] - expected[inner])
    assert np.median(error) < 1.5 and np.percentile(error, 99) < 6
    assert report.texels_seen > 0.8 * len(texels.face)


def test_occluded_points_take_no_colour_from_the_frame(real_calibration):
    calibration = real_calibration
    back = _grid(-0.25, 0.25, -0.3, 0.3, 1.6)
    front = _grid(-0.08, 0.08, -0.08, 0.08, 1.2, n=6)
    vertices = np.concatenate([back[0], front[0]])
    faces = np.concatenate([back[1], front[1] + len(back[0])])
    uv = np.concatenate([back[2] * [0.5, 1.0], front[2] * [0.45, 1.0] + [0.55, 0.0]])
    mesh = _plane_mesh(vertices, faces, uv)
    image = np.zeros((calibration.color.height, calibration.color.width, 3), np.uint8)
    texels = rasterize_atlas(mesh, 128)
    index, colour, weight = frame_samples(FrameView(image, vertices), mesh, texels, calibration,
                                          AppearanceConfig(bake_size=128))
    points = np.einsum("tk,tkd->td", texels.barycentric, vertices[faces[texels.face]])
    on_back = points[:, 2] > 1.5
    # A back texel is hidden when the ray from the colour camera's centre to it crosses the front square.
    centre = -calibration.depth_to_color_R.T @ calibration.depth_to_color_t
    s = (1.2 - centre[2]) / (points[:, 2] - centre[2])
    crossing = centre[:2] + s[:, None] * (points[:, :2] - centre[:2])
    hidden = on_back & (np.abs(crossing) < 0.075).all(axis=1)
    clear = on_back & (np.abs(crossing) > 0.09).any(axis=1) & (np.abs(points[:, :2]) < [0.22, 0.27]).all(axis=1)
    assert hidden.sum() > 50
    sampled = np.zeros(len(points), bool)
    sampled[index] = True
    assert not sampled[hidden].any()
    assert sampled[clear].mean() > 0.95


def test_robust_blend_rejects_outliers_and_solves_gains():
    rng = np.random.default_rng(0)
    count, frames = 400, 12
    truth = rng.uniform(30, 220, (count, 3))
    gains = np.exp(rng.normal(0, 0.1, (frames, 3)))
    gains /= np.exp(np.log(gains).mean(0))
    index = np.tile(np.arange(count), frames)
    frame = np.repeat(np.arange(frames), count)
    colour = truth[index] * gains[frame]
    bleed = rng.random(len(index)) < 0.1
    colour[bleed] = 20.0  # background bleeding in
    blended, total, solved = robust_blend(index, colour.astype(np.float32), np.ones(len(index)), frame, count, frames,
                                          AppearanceConfig(iterations=4))
    assert np.abs(solved - gains).max() < 0.03
    assert np.median(np.abs(blended - truth)) < 2.0


def test_saved_texture_reads_back_and_a_missing_one_says_what_to_do(tmp_path):
    vertices, faces, uv = _grid(-0.2, 0.2, -0.2, 0.2, 1.0, n=4)
    mesh = _plane_mesh(vertices, faces, uv)
    mesh.texture = np.full((16, 16, 3), 90, np.uint8)
    with pytest.raises(AppearanceError, match="pina-studio texture"):
        load_appearance(tmp_path)
    save_appearance(tmp_path, mesh)
    back = load_appearance(tmp_path)
    assert np.array_equal(back.texture, mesh.texture) and np.array_equal(back.uv_faces, mesh.uv_faces)
    assert (back.vertex_colors() == 90).all()


# ----------------------------------------------------------------------- bad inputs
@pytest.fixture(scope="module")
def colourless_recording(tmp_path_factory):
    """A two-frame recording with a depth track only."""
    from capture.recording import record
    from capture.subjects import BodySubject
    from capture.synthetic import SyntheticSource

    path = tmp_path_factory.mktemp("depth_only") / "depth_only.mkv"
    with SyntheticSource(BodySubject("turn", num_frames=2), num_frames=2, render_color=False) as source:
        record(source, path)
    return path


def test_a_recording_without_colour_is_one_sentence_and_the_shape_stays(plain_avatar, colourless_recording, capsys):
    from app.cli import main

    before = sorted(p.name for p in plain_avatar.iterdir())
    assert main(["texture", str(plain_avatar), str(colourless_recording), "--quiet"]) == 2
    error = capsys.readouterr().err
    assert "no colour track" in error and "Traceback" not in error and error.count("\n") == 1
    assert sorted(p.name for p in plain_avatar.iterdir()) == before  # nothing written, nothing lost


def test_an_avatar_from_before_textures_still_exports_its_shape(plain_avatar, tmp_path, capsys):
    from app.cli import main

    assert main(["export", str(plain_avatar), "--resolution", "24", "--out", str(tmp_path / "a.glb"), "--quiet"]) == 0
    assert "no texture" in capsys.readouterr().out
    assert main(["mesh", str(plain_avatar), "--resolution", "24", "--out", str(tmp_path / "a.ply")]) == 0
    assert (tmp_path / "a.ply").stat().st_size > 0


def test_textured_mesh_files_carry_the_colour(tmp_path):
    import trimesh

    from core.export.appearance import write_textured_mesh

    vertices, faces, uv = _grid(-0.2, 0.2, -0.2, 0.2, 1.0, n=4)
    mesh = _plane_mesh(vertices, faces, uv)
    mesh.texture = np.zeros((32, 32, 3), np.uint8)
    mesh.texture[:, 16:] = (200, 30, 40)  # the right half (u > 0.5) red
    paths = write_textured_mesh(mesh, tmp_path / "m.obj")
    assert [p.name for p in paths] == ["m.obj", "m.mtl", "m.png"]
    loaded = trimesh.load(tmp_path / "m.obj", process=False)
    assert loaded.visual.uv.shape == (len(vertices), 2) and loaded.visual.material.image.size == (32, 32)
    write_textured_mesh(mesh, tmp_path / "m.ply")
    colours = trimesh.load(tmp_path / "m.ply", process=False).visual.vertex_colors[:, :3]
    right = vertices[:, 0] > 0.05
    assert (colours[right] == (200, 30, 40)).all() and (colours[vertices[:, 0] < -0.05] == 0).all()


def test_the_light_is_divided_out_of_the_texture():
    """Texels seen in frames where the person faces different ways, shaded by a light fixed to the
    camera (Lambert with ambient, as the synthetic capture) and each frame's RGB gain: the fitted
    light follows the true shading, and the blended colour is the albedo (up to one scale)."""
    from core.export.appearance_bake import blend_lit, shading

    rng = np.random.default_rng(1)
    count, frames = 3000, 16
    albedo = rng.uniform(40, 200, (count, 3))
    gains = np.exp(rng.normal(0, 0.05, (frames, 3)))
    towards = np.array([-0.35, -0.5, -0.8]) / np.linalg.norm([-0.35, -0.5, -0.8])
    index = np.tile(np.arange(count), frames)
    frame = np.repeat(np.arange(frames), count)
    normals = rng.normal(size=(len(index), 3))
    normals[:, 2] = -np.abs(normals[:, 2]) - 0.3  # facing the camera (colour frame: −z)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    true_shading = 0.35 + 0.65 * np.clip(normals @ towards, 0, None)
    colour = (albedo[index] * gains[frame] * true_shading[:, None]).astype(np.float32)
    blended, _, _, light = blend_lit(index, colour, np.ones(len(index)), frame, count, frames, AppearanceConfig(),
                                     normals.astype(np.float16))
    fitted = shading(light, normals)
    assert np.corrcoef(fitted, true_shading)[0, 1] > 0.98
    scale = np.median(blended / albedo)
    assert np.median(np.abs(blended / scale - albedo)) < 3.0
    unlit = blend_lit(index, colour, np.ones(len(index)), frame, count, frames, AppearanceConfig())[0]
    unlit_error = np.median(np.abs(unlit / np.median(unlit / albedo) - albedo))
    assert unlit_error > 2 * np.median(np.abs(blended / scale - albedo))


def test_a_posed_mesh_of_the_exact_mode_takes_the_texture(plain_avatar, tmp_path):
    """`mesh --frame K` (meshed anew in posed space) takes each vertex's colour from the textured
    mesh skinned into the same pose: a texture red on the body's +x side, blue on its −x side."""
    import shutil

    import trimesh

    from app.cli import main
    from core.export.appearance import TexturedMesh, save_appearance

    folder = tmp_path / "avatar"
    shutil.copytree(plain_avatar, folder)
    shape = trimesh.load(folder / "canonical.ply", process=False) if (folder / "canonical.ply").is_file() else None
    if shape is None:
        from app.commands.common import load_avatar as _load_avatar

        shape = _load_avatar(folder, "cpu").canonical_mesh(24)
    vertices = np.asarray(shape.vertices, np.float32)
    faces = np.asarray(shape.faces, np.int64)
    u = np.where(vertices[:, 0] > 0, 0.75, 0.25)
    uv = np.stack([u, np.full(len(u), 0.5)], axis=1).astype(np.float32)
    texture = np.zeros((16, 16, 3), np.uint8)
    texture[:, 8:] = (220, 20, 20)
    texture[:, :8] = (20, 20, 220)
    save_appearance(folder, TexturedMesh(vertices, faces, np.arange(len(vertices)), uv, faces, texture))
    assert main(["mesh", str(folder), "--frame", "0", "--resolution", "24", "--out", str(tmp_path / "f.ply")]) == 0
    posed = trimesh.load(tmp_path / "f.ply", process=False)
    colours = posed.visual.vertex_colors[:, :3].astype(int)
    red, blue = (colours[:, 0] > 150) & (colours[:, 2] < 100), (colours[:, 2] > 150) & (colours[:, 0] < 100)
    assert (red | blue).mean() > 0.95 and red.mean() > 0.1 and blue.mean() > 0.1  # the texture's, not grey
    # (The untrained tiny avatar's posed SDF bulges on its −x side; its +x side follows the skinned mesh.)
    side = np.asarray(posed.vertices)[:, 0] - np.median(np.asarray(posed.vertices)[:, 0])
    assert red[side > 0.1].mean() > 0.9
