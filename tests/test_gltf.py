"""Rigged glTF export: the file passes the Khronos validator, its skeleton, skin, clips and
baked morph targets are right, its skinning reproduces our fast posed mesh, trimesh and a
real viewer (three.js in headless Chromium) load it, and the CLI's errors are one sentence.

The avatar is a tiny unfitted one (networks at their initialisation, a sphere-like
surface at 32³, capped where it leaves the canonical box, with spread-out skinning weights:
a harder case for LBS than a body), with some pose dependence given to its SDF so that
baking has a shape to follow.
"""

import dataclasses
import importlib.util
import json
import shutil
import subprocess
import sys
import types
from pathlib import Path

import cv2
import numpy as np
import pygltflib
import pytest
import torch
import trimesh
from hang_guard import HANG_GUARD_S
from scipy.spatial.transform import Rotation

from app.cli import main
from core.avatar.avatar import AVATAR_FILE, Avatar
from core.avatar.rig import pose_transforms, rig_avatar, skin
from core.body import skeleton
from core.body.body import BodyModel
from core.export import gltf as gltf_module
from core.export.gltf import (
    ExportCancelled,
    ExportError,
    bake_morph_targets,
    baked_frames,
    export_glb,
    export_mesh,
    quantize_normalized_short,
    read_accessor,
    read_posed_vertices,
)
from core.fit.config import PRESETS
from core.fit.data import FitData
from core.fit.loop import build_model
from core.model.pina import canonical_body
from core.motion.motion import Motion, load_motion

GLTF_VIEW = Path(__file__).resolve().parents[1] / "scripts" / "gltf_view"
BLENDER_COMPARE = Path(__file__).resolve().parents[1] / "scripts" / "blender_compare.py"
MAX_TARGETS = 6
MM = 1e-3


# ----------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def avatar_dir(tmp_path_factory) -> Path:
    """A saved tiny avatar: untrained networks, SDF made to depend on the pose."""
    body_model = BodyModel.load()
    poses = torch.zeros(2, 24, 3)
    poses[1, skeleton.JOINT_INDEX["left_knee"], 0] = 0.8
    data = FitData(types.SimpleNamespace(frame_indices=np.arange(2)), np.arange(2), poses, torch.zeros(2, 3),
                   canonical_body(body_model, body_model.default_phenotype()))
    torch.manual_seed(0)
    model = build_model(data, PRESETS["tiny"], body_model)
    # the initial SDF ignores its pose inputs (the last columns of the first layer): give them weights, small
    # enough over the 69 pose values that a few Newton steps still reach each frame's surface
    with torch.no_grad():
        first = model.sdf.layers[0].weight
        first[:, -model.sdf.pose_input_dim:] = 0.02 * torch.randn(
            first.shape[0], model.sdf.pose_input_dim, generator=torch.Generator().manual_seed(0))
    folder = tmp_path_factory.mktemp("avatar")
    Avatar.save(model, data, PRESETS["tiny"], folder)
    return folder


@pytest.fixture(scope="module")
def avatar(avatar_dir):
    return Avatar.load(avatar_dir, BodyModel.load())


@pytest.fixture(scope="module")
def rig(avatar):
    return rig_avatar(avatar, 32)


@pytest.fixture(scope="module")
def motions() -> list[Motion]:
    """Two short clips of shipped motions: a squat (baked) and arm raises."""
    squat, arms = load_motion("squat"), load_motion("arm_raises")
    return [Motion(squat.poses[30:50], squat.trans[30:50], squat.fps, "squat"),
            Motion(arms.poses[20:60:4], arms.trans[20:60:4], arms.fps / 4, "arm_raises")]


@pytest.fixture(scope="module")
def export(avatar, rig, motions, tmp_path_factory):
    """The exported file and the progress reports it gave."""
    reports = []
    path = export_glb(avatar, tmp_path_factory.mktemp("glb") / "avatar.glb", motions, baked=motions[0], rig=rig,
                      max_targets=MAX_TARGETS, progress=lambda fraction, text: reports.append((fraction, text)))
    return path, reports


@pytest.fixture(scope="module")
def gltf(export) -> pygltflib.GLTF2:
    return pygltflib.GLTF2().load(str(export[0]))


@pytest.fixture(scope="session")
def node_tools() -> Path:
    """scripts/gltf_view with its npm packages (``npm ci`` when missing); skips without node/npm."""
    if shutil.which("node") is None or shutil.which("npm") is None:
        pytest.skip("node and npm are not installed (Debian: apt-get install nodejs npm)")
    if not (GLTF_VIEW / "node_modules" / "gltf-validator").exists():
        subprocess.run(["npm", "ci", "--no-audit", "--no-fund"], cwd=GLTF_VIEW, check=True, capture_output=True)
    return GLTF_VIEW


def fast_mesh(avatar, rig, motion: Motion, frame: int) -> np.ndarray:
    """Our fast posed mesh (V, 3) at one frame of a motion."""
    return skin(rig, pose_transforms(avatar, motion.poses[frame:frame + 1], motion.trans[frame:frame + 1]))[0].numpy()


# ----------------------------------------------------------------------- the file
def test_file_passes_the_khronos_validator_with_no_errors_or_warnings(export, node_tools):
    result = subprocess.run(["node", "validate.mjs", str(export[0])], cwd=node_tools, capture_output=True, text=True)
    report = json.loads(result.stdout)
    assert result.returncode == 0, report["messages"]
    assert report["errors"] == 0 and report["warnings"] == 0, report["messages"]


def test_validator_reports_errors_in_a_broken_file(export, node_tools, tmp_path):
    broken = tmp_path / "broken.glb"
    data = bytearray(export[0].read_bytes())
    broken.write_bytes(bytes(data[: len(data) // 2]))
    result = subprocess.run(["node", "validate.mjs", str(broken)], cwd=node_tools, capture_output=True, text=True)
    assert result.returncode == 1 and json.loads(result.stdout)["errors"] > 0


def test_skeleton_is_the_24_joints_resting_in_the_da_pose(gltf, avatar):
    skin_ = gltf.skins[0]
    assert len(skin_.joints) == 24
    names = [gltf.nodes[node].name for node in skin_.joints]
    assert names == list(skeleton.JOINT_NAMES)
    for joint, node in enumerate(skin_.joints):
        children = {names[skin_.joints.index(child)] for child in gltf.nodes[node].children}
        assert children == {skeleton.JOINT_NAMES[c] for c, p in enumerate(skeleton.PARENTS) if p == joint}
    body = avatar.body_model
    da_pose = skeleton.canonical_pose().float()[None]
    _, da_joints = body.skinning_transforms(da_pose, torch.zeros(1, 3), avatar.model.bind_joints[None])
    world = np.eye(4)[None].repeat(24, 0)
    for joint, node in enumerate(skin_.joints):
        n = gltf.nodes[node]
        local = np.eye(4)
        local[:3, :3] = Rotation.from_quat(n.rotation).as_matrix()
        local[:3, 3] = n.translation
        world[joint] = (world[skeleton.PARENTS[joint]] if joint else np.eye(4)) @ local
    np.testing.assert_allclose(world[:, :3, 3], da_joints[0].numpy(), atol=1e-5)
    inverse_bind = read_accessor(gltf, skin_.inverseBindMatrices).reshape(24, 4, 4).transpose(0, 2, 1)
    np.testing.assert_allclose(world @ inverse_bind, np.eye(4)[None].repeat(24, 0), atol=1e-5)


def test_skin_weights_are_the_rigs_top_four_summing_to_one(gltf, rig):
    attributes = gltf.meshes[0].primitives[0].attributes
    joints, weights = read_accessor(gltf, attributes.JOINTS_0), read_accessor(gltf, attributes.WEIGHTS_0)
    assert gltf.accessors[attributes.JOINTS_0].componentType == pygltflib.UNSIGNED_BYTE
    np.testing.assert_allclose(weights.sum(1), 1.0, atol=1e-6)
    assert (joints < 24).all() and (joints[weights == 0] == 0).all()
    dense = np.zeros((rig.num_vertices, 24))
    np.put_along_axis(dense, joints.astype(int), weights, 1)
    expected = np.zeros_like(dense)
    np.put_along_axis(expected, rig.joints, rig.weights, 1)
    np.testing.assert_allclose(dense, expected, atol=1e-6)
    np.testing.assert_allclose(read_accessor(gltf, attributes.POSITION), rig.vertices, atol=1e-7)


def test_clips_have_the_motions_duration_and_keyframes(gltf, motions):
    assert [clip.name for clip in gltf.animations] == ["squat", "arm_raises"]
    for clip, motion, extra in zip(gltf.animations, motions, (1, 0)):
        assert len(clip.channels) == 24 + 1 + extra  # rotations, root translation, baked morph weights
        paths = [(channel.target.path, channel.target.node) for channel in clip.channels]
        assert sum(path == "rotation" for path, _ in paths) == 24
        assert ("translation", gltf.skins[0].joints[0]) in paths
        joint_sampler = clip.samplers[clip.channels[0].sampler]
        times = read_accessor(gltf, joint_sampler.input)
        assert len(times) == motion.num_frames
        assert times[-1] == pytest.approx(motion.duration, abs=1e-6)
        assert all(sampler.interpolation == "LINEAR" for sampler in clip.samplers)
        quaternions = read_accessor(gltf, joint_sampler.output)
        np.testing.assert_allclose(np.linalg.norm(quaternions, axis=1), 1.0, atol=1e-6)


@pytest.mark.parametrize("clip", [0, 1])
def test_gltf_skinning_at_frame_k_matches_the_fast_posed_mesh(export, avatar, rig, motions, clip):
    """Clip 1 is plain skinning; clip 0 is baked: a kept frame shows its own morph target, a
    frame between kept ones the linear blend of its neighbours' targets."""
    motion = motions[clip]
    targets = bake_morph_targets(avatar, rig, motion, MAX_TARGETS) if clip == 0 else {0: 0.0}
    kept = np.array(list(targets))
    for frame in (0, motion.num_frames // 2, motion.num_frames - 1):
        blend = [np.interp(frame, kept, np.eye(len(kept))[k]) for k in range(len(kept))]
        morphed = dataclasses.replace(rig, vertices=rig.vertices + sum(w * d for w, d in zip(blend, targets.values())))
        ours = fast_mesh(avatar, morphed, motion, frame)
        distance = np.linalg.norm(read_posed_vertices(export[0], clip, frame) - ours, axis=1)
        assert distance.max() < 1 * MM


def test_baked_targets_follow_each_frames_pose_conditioned_surface(gltf, export, avatar, rig, motions, monkeypatch):
    """The pose-dependent part of the targets (the drape, added to it, is tested in test_drape)."""
    primitive = gltf.meshes[0].primitives[0]
    assert len(primitive.targets) == MAX_TARGETS == len(gltf.meshes[0].weights)
    assert all(gltf.accessors[target["POSITION"]].count == rig.num_vertices for target in primitive.targets)
    motion = motions[0]
    monkeypatch.setattr(gltf_module, "draped_offsets", lambda rig, garment, vertices, transforms: 0.0)
    targets = bake_morph_targets(avatar, rig, motion, MAX_TARGETS)
    # the untrained sphere leaves the canonical box: meshing caps it just outside the box, where
    # the field has no zero level to land on (core.mesh.meshing); the surface proper lies inside
    inside = ((rig.vertices >= avatar.model.box_min.numpy()) & (rig.vertices <= avatar.model.box_max.numpy())).all(1)
    vertices = torch.as_tensor(rig.vertices[inside])
    for frame, delta in targets.items():
        condition = avatar.pose_condition(torch.as_tensor(motion.poses[frame], dtype=torch.float32)[None])
        with torch.no_grad():
            before = avatar.model.sdf(vertices, condition.expand(len(vertices), -1)).abs().mean()
            moved = vertices + torch.as_tensor(delta[inside])
            after = avatar.model.sdf(moved, condition.expand(len(vertices), -1)).abs()
        assert after.mean() < 0.01 * before  # a few Newton steps land on the zero level set
    weights = gltf.animations[0].channels[-1]
    assert weights.target.path == "weights" and weights.target.node == 0
    kept = np.array(list(targets))
    sampler = gltf.animations[0].samplers[weights.sampler]
    np.testing.assert_allclose(read_accessor(gltf, sampler.input), kept / motion.fps, atol=1e-6)
    np.testing.assert_allclose(read_accessor(gltf, sampler.output).reshape(len(kept), -1), np.eye(len(kept)))


def test_baked_targets_are_quantized_shorts_within_a_tenth_of_a_millimetre(gltf, avatar, rig, motions):
    """KHR_mesh_quantization: normalized SHORT deltas (metres, the base positions' identity
    transform), 8-byte elements, the extension used and required; decoded back within 0.1 mm."""
    assert gltf.extensionsUsed == gltf.extensionsRequired == ["KHR_mesh_quantization"]
    targets = bake_morph_targets(avatar, rig, motions[0], MAX_TARGETS)
    for target, delta in zip(gltf.meshes[0].primitives[0].targets, targets.values()):
        accessor = gltf.accessors[target["POSITION"]]
        assert (accessor.componentType, accessor.normalized, accessor.type) == (pygltflib.SHORT, True, "VEC3")
        assert gltf.bufferViews[accessor.bufferView].byteStride == 8
        assert np.abs(delta).max() > 1 * MM  # a shape worth storing, not zeros
        assert np.abs(read_accessor(gltf, target["POSITION"]) - delta).max() <= 0.1 * MM


def test_quantization_refuses_values_a_normalized_short_cannot_hold():
    np.testing.assert_array_equal(quantize_normalized_short(np.array([[-1.0, 0.0, 1.0]])), [[-32767, 0, 32767]])
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        quantize_normalized_short(np.array([[0.0, 1.5, 0.0]]))


def test_reader_reads_the_sparse_float_targets_of_earlier_files():
    rows, values = np.array([1], np.uint32), np.array([[1.0, 2.0, 3.0]], np.float32)
    gltf = pygltflib.GLTF2(bufferViews=[pygltflib.BufferView(buffer=0, byteOffset=0, byteLength=4),
                                        pygltflib.BufferView(buffer=0, byteOffset=4, byteLength=12)],
                           accessors=[pygltflib.Accessor(componentType=pygltflib.FLOAT, count=3, type="VEC3",
                                                         sparse=pygltflib.Sparse(
                                                             count=1, indices=pygltflib.AccessorSparseIndices(
                                                                 bufferView=0, componentType=pygltflib.UNSIGNED_INT),
                                                             values=pygltflib.AccessorSparseValues(bufferView=1)))])
    gltf.set_binary_blob(rows.tobytes() + values.tobytes())
    np.testing.assert_array_equal(read_accessor(gltf, 0), [[0, 0, 0], [1, 2, 3], [0, 0, 0]])


def test_trimesh_loads_the_rest_geometry(export, rig):
    scene = trimesh.load(export[0])
    (mesh,) = scene.geometry.values()
    assert len(mesh.faces) == len(rig.faces)
    np.testing.assert_allclose(np.sort(mesh.vertices, axis=0), np.sort(rig.vertices, axis=0), atol=1e-6)


def test_progress_reaches_one_in_order(export):
    fractions = [fraction for fraction, _ in export[1]]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert {"baking shapes", "writing the glTF file", "done"} <= {text for _, text in export[1]}


def test_cancelled_export_writes_nothing(avatar, rig, motions, tmp_path):
    with pytest.raises(ExportCancelled):
        export_glb(avatar, tmp_path / "a.glb", motions, baked=motions[0], rig=rig, should_stop=lambda: True)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_canonical_mesh_export_by_suffix(rig, tmp_path, suffix):
    path = export_mesh(rig, tmp_path / f"canonical{suffix}")
    mesh = trimesh.load(path, process=False)
    assert len(mesh.faces) == len(rig.faces)
    np.testing.assert_allclose(mesh.vertices, rig.vertices, atol=1e-6)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]


def test_mesh_export_refuses_another_suffix(rig, tmp_path):
    with pytest.raises(ExportError, match=r"\.ply or \.obj"):
        export_mesh(rig, tmp_path / "canonical.stl")


# ----------------------------------------------------------------------- a real viewer
def test_three_js_plays_the_clip_like_our_fast_mesh(export, avatar, rig, motions, node_tools, tmp_path):
    if shutil.which("chromium") is None:
        pytest.skip("Chromium is not installed (Debian: apt-get install chromium)")
    motion, last = motions[1], motions[1].num_frames - 1
    result = subprocess.run([sys.executable, str(node_tools / "check.py"), str(export[0]), "--clip", "arm_raises",
                             "--frame", "0", "--frame", str(last), "--out", str(tmp_path)],
                            capture_output=True, text=True, timeout=HANG_GUARD_S)
    assert result.returncode == 0, result.stderr + result.stdout
    for frame in (0, last):
        three = np.asarray(json.loads((tmp_path / f"frame_{frame}.json").read_text())["vertices"])
        assert np.linalg.norm(three - fast_mesh(avatar, rig, motion, frame), axis=1).max() < 1 * MM
        image = cv2.imread(str(tmp_path / f"frame_{frame}.png"))
        background = image[0, 0].astype(int)
        covered = (np.abs(image.astype(int) - background).sum(-1) > 30).mean()
        assert 0.05 < covered < 0.9  # the avatar is drawn, framed in the picture


def test_three_js_shows_the_baked_shape(export, node_tools, tmp_path):
    if shutil.which("chromium") is None:
        pytest.skip("Chromium is not installed (Debian: apt-get install chromium)")
    result = subprocess.run([sys.executable, str(node_tools / "check.py"), str(export[0]), "--clip", "squat",
                             "--frame", "9", "--out", str(tmp_path)],
                            capture_output=True, text=True, timeout=HANG_GUARD_S)
    assert result.returncode == 0, result.stderr + result.stdout  # three.js within 1 mm of read_posed_vertices
    influences = json.loads((tmp_path / "frame_9.json").read_text())["morph_influences"]
    assert len(influences) == MAX_TARGETS and sum(influences) == pytest.approx(1.0) and max(influences) < 1


# ----------------------------------------------------------------------- the CLI
def test_cli_exports_a_validating_glb(avatar_dir, tmp_path, node_tools, capsys):
    out = tmp_path / "avatar.glb"
    assert main(["export", str(avatar_dir), "--motion", "walk_in_place", "--resolution", "24",
                 "--out", str(out), "--quiet"]) == 0
    assert "walk_in_place (120 frames, 3.97 s)" in capsys.readouterr().out
    result = subprocess.run(["node", "validate.mjs", str(out)], cwd=node_tools, capture_output=True, text=True)
    assert result.returncode == 0 and [p.name for p in tmp_path.iterdir()] == ["avatar.glb"]


@pytest.mark.parametrize("case", ["bad motion", "damaged avatar", "unwritable path", "baked without motion",
                                  "motion into a ply"])
def test_cli_errors_are_one_sentence_with_exit_code_2(avatar_dir, tmp_path, capsys, case):
    avatar, out, extra = avatar_dir, tmp_path / "out.glb", ["--motion", "squat"]
    if case == "bad motion":
        extra = ["--motion", str(tmp_path / "missing.bvh")]
    elif case == "damaged avatar":
        avatar = tmp_path / "damaged"
        avatar.mkdir()
        (avatar / AVATAR_FILE).write_bytes((avatar_dir / AVATAR_FILE).read_bytes()[:1000])
    elif case == "unwritable path":
        out = tmp_path / "no such folder" / "out.glb"
    elif case == "baked without motion":
        extra = ["--baked"]
    else:
        out = tmp_path / "out.ply"
    assert main(["export", str(avatar), *extra, "--resolution", "24", "--out", str(out), "--quiet"]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    # a bad argument is named by the parser before any work ("pina-studio export: error: argument --out: ...")
    assert len(error) == 1 and error[0].startswith(("pina-studio: error:", "pina-studio export: error: argument "))
    assert not out.exists()


# ----------------------------------------------------------------------- Blender
BLENDER_TOLERANCE = 0.1 * MM  # Blender deforms in float32 like three.js: measured 0.0005 mm


@pytest.fixture(scope="module")
def blender_compare():
    """scripts/blender_compare.py as a module; skips, saying why, without a Python that has bpy
    (``.venv-blender``, made by ``scripts/setup.sh dev``)."""
    spec = importlib.util.spec_from_file_location("blender_compare", BLENDER_COMPARE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    reason = module.blender_missing(module.find_blender_python())
    if reason:
        pytest.skip(reason)
    return module


@pytest.fixture(scope="module")
def blender_clips(blender_compare, export, motions, tmp_path_factory) -> list:
    """Blender's import of the exported file posed at the first, a middle and the last keyframe
    of each clip (the baked squat's middle keyframe lies between two kept frames)."""
    out = tmp_path_factory.mktemp("blender")
    return [blender_compare.run_blender_check(blender_compare.find_blender_python(), export[0], str(clip),
                                              [0, motion.num_frames // 2, motion.num_frames - 1], out / str(clip))
            for clip, motion in enumerate(motions)]


def test_blender_imports_the_skeleton_mesh_shape_keys_and_clips(blender_clips, rig, motions):
    report = blender_clips[0].report
    assert report["importer_messages"] == []
    objects = {entry["name"]: entry for entry in report["objects"]}
    armatures = [entry for entry in report["objects"] if entry["type"] == "ARMATURE"]
    assert len(armatures) == 1
    assert armatures[0]["bones"] == {name: skeleton.JOINT_NAMES[parent] if parent >= 0 else None
                                     for name, parent in zip(skeleton.JOINT_NAMES, skeleton.PARENTS)}
    mesh = objects[report["skinned_mesh"]]
    assert (mesh["vertices"], mesh["faces"], mesh["vertex_groups"]) == (rig.num_vertices, len(rig.faces), 24)
    assert mesh["shape_keys"] == ["Basis"] + [f"frame {frame}" for frame in baked_frames(motions[0].num_frames,
                                                                                         MAX_TARGETS)]
    actions = {action["name"]: action for action in report["actions"]}
    assert set(actions) == {"squat", "arm_raises"}
    for motion in motions:  # Blender keys glTF second t at frame t · fps
        assert actions[motion.name]["frame_range"] == pytest.approx([0, motion.duration * report["fps"]], abs=1e-3)
    assert actions["squat"]["fcurves"] == {f"OB{armatures[0]['name']}": 24 * 4 + 3,
                                           f"KE{report['skinned_mesh']}": MAX_TARGETS}


@pytest.mark.parametrize("clip", [0, 1])
def test_blender_plays_the_clips_like_our_fast_mesh(blender_compare, blender_clips, export, avatar, rig, motions,
                                                    clip):
    """Clip 1 is plain skinning, clip 0 baked: Blender's shape keys and armature give our mesh."""
    targets = blender_compare.file_morph_targets(export[0]) if clip == 0 else None
    rows = blender_compare.compare_clip(avatar, rig, motions[clip], blender_clips[clip], targets)
    assert [row["keyframe"] for row in rows] == [0, motions[clip].num_frames // 2, motions[clip].num_frames - 1]
    assert all(row["paired_by"] == "order" for row in rows)
    assert max(row["max_mm"] for row in rows) < BLENDER_TOLERANCE / MM


def test_blender_shows_the_baked_shape_not_the_bare_skin(blender_compare, blender_clips, avatar, rig, motions):
    bare = blender_compare.fast_posed_mesh(avatar, rig, motions[0], 0)
    assert np.linalg.norm(blender_clips[0].frames[0].vertices - bare, axis=1).max() > 1 * MM


def test_blender_vertices_merged_on_import_are_paired_by_position(blender_compare, export, avatar, rig, motions,
                                                                  tmp_path):
    last = motions[1].num_frames - 1
    merged = blender_compare.run_blender_check(blender_compare.find_blender_python(), export[0], "arm_raises",
                                               [last], tmp_path, merge_vertices=True)
    (row,) = blender_compare.compare_clip(avatar, rig, motions[1], merged)
    assert row["paired_by"] == "nearest" and row["pairing_gap_mm"] < 0.01
    assert row["max_mm"] < BLENDER_TOLERANCE / MM


@pytest.mark.parametrize("case", ["not a glb", "truncated", "unknown clip", "keyframe past the end"])
def test_blender_check_refuses_bad_input_in_one_sentence(blender_compare, export, tmp_path, case):
    glb, extra = export[0], ["--clip", "arm_raises", "--keyframe", "0"]
    if case in ("not a glb", "truncated"):
        glb = tmp_path / "avatar.glb"
        data = export[0].read_bytes()
        glb.write_bytes(b"{}" if case == "not a glb" else data[: len(data) // 2])
    elif case == "unknown clip":
        extra = ["--clip", "walk"]
    else:
        extra = ["--clip", "arm_raises", "--keyframe", "999"]
    result = subprocess.run([str(blender_compare.find_blender_python()), str(blender_compare.CHECK_SCRIPT), str(glb),
                             *extra, "--out", str(tmp_path / "out")],
                            capture_output=True, text=True, timeout=HANG_GUARD_S)
    assert result.returncode == 2 and not (tmp_path / "out").exists()
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith("blender_check.py: ") and line.endswith(".")


def test_an_exported_clip_reimports_as_the_same_motion(avatar, rig, motions, tmp_path):
    """Our own .glb, read back as a motion (core.motion.gltf_motion + core.motion.retarget), gives the clip's
    joint rotations (the body's bones point where our T-pose skeleton's do: Anny's average build)."""
    from scipy.spatial.transform import Rotation

    from core.motion.gltf_motion import clip_names

    path = export_glb(avatar, tmp_path / "clips.glb", motions, rig=rig)
    assert clip_names(path) == [motion.name for motion in motions]
    for motion in motions:
        loaded = load_motion(path, clip=motion.name)
        assert loaded.num_frames == motion.num_frames and loaded.fps == pytest.approx(motion.fps, rel=1e-4)
        relative = (Rotation.from_rotvec(loaded.poses.reshape(-1, 3)).inv()
                    * Rotation.from_rotvec(motion.poses.reshape(-1, 3)))
        assert np.degrees(relative.magnitude()).max() < 1.0
        shift = loaded.trans - motion.trans  # the root node carries the bind pelvis on top of the translation
        np.testing.assert_allclose(shift, np.broadcast_to(shift[:1], shift.shape), atol=1e-5)


# ----------------------------------------------------------------------- the texture
def colour_field(points: np.ndarray) -> np.ndarray:
    """(N, 3) colour 0..255 of canonical points (N, 3): each channel a wave of the position (15 cm
    period), so that a viewer's colours can be checked by position."""
    phases = 2 * np.pi * points / 0.15
    return 128 + 100 * np.stack([np.sin(phases[:, 1]), np.cos(phases[:, 0]), np.sin(phases[:, 2] + phases[:, 1])], 1)


@pytest.fixture(scope="module")
def textured_rig(rig):
    """The tiny rig split along an xatlas atlas, with a 256² texture of :func:`colour_field`, its
    charts padded as the bake pads them."""
    from core.export.appearance import rasterize_atlas, unwrap
    from core.export.appearance_bake import pad_charts

    mesh = unwrap(rig.vertices, rig.faces, 256)
    texels = rasterize_atlas(mesh, 256)
    points = np.einsum("tk,tkd->td", texels.barycentric, rig.vertices[rig.faces[texels.face]])
    texture, covered = np.zeros((256, 256, 3)), np.zeros((256, 256), bool)
    texture[texels.rows, texels.cols], covered[texels.rows, texels.cols] = colour_field(points), True
    texture = np.clip(np.rint(pad_charts(texture, covered, 4)), 0, 255).astype(np.uint8)
    split = mesh.uv_vertex
    return dataclasses.replace(rig, vertices=rig.vertices[split], faces=mesh.uv_faces, normals=rig.normals[split],
                               joints=rig.joints[split], weights=rig.weights[split], uv=mesh.uv, texture=texture)


@pytest.fixture(scope="module")
def textured_export(avatar, textured_rig, motions, tmp_path_factory):
    return export_glb(avatar, tmp_path_factory.mktemp("textured") / "avatar.glb", motions, baked=motions[0],
                      rig=textured_rig, max_targets=3)


def test_textured_glb_has_a_base_colour_texture_and_validates(textured_export, textured_rig, node_tools):
    gltf = pygltflib.GLTF2().load(str(textured_export))
    material = gltf.materials[gltf.meshes[0].primitives[0].material]
    assert material.pbrMetallicRoughness.baseColorTexture.index == 0
    assert gltf.images[0].mimeType == "image/jpeg" and gltf.images[0].bufferView is not None
    texcoord = read_accessor(gltf, gltf.meshes[0].primitives[0].attributes.TEXCOORD_0)
    assert np.allclose(texcoord[:, 1], 1 - textured_rig.uv[:, 1], atol=1e-6)
    assert len(gltf.skins) == 1 and len(gltf.meshes[0].primitives[0].targets) == 3
    result = subprocess.run(["node", "validate.mjs", str(textured_export)], cwd=node_tools, capture_output=True,
                            text=True)
    report = json.loads(result.stdout)
    assert report["errors"] == 0 and report["warnings"] == 0, report["messages"]


# ----------------------------------------------------------------------- the texture, in a viewer's pixels
COLOUR_TOLERANCE = 8.0
"""Largest median |difference| (0..255, per channel) of a viewer's unlit render from ours inside the
avatar's silhouette: measured 2–5 in three.js and Blender (the file's JPEG, chroma subsampled, and the
viewers' mipmaps or pixel filter against our plain bilinear lookup), against ≥ 58 for flipped UVs and
≥ 64 without the texture (docs/experiments/appearance.md)."""
VIEW_SIZE = (180, 240)  # width, height of the compared renders, pixels


@pytest.fixture(scope="module")
def view_camera(avatar, textured_rig, motions) -> tuple[float, float, float, float]:
    """x, y, z (world metres) and vertical field of view (degrees) of a camera in front of the
    textured rig at keyframe 0 of the arm raises, looking along −z, the avatar filling most of the frame."""
    posed = fast_mesh(avatar, textured_rig, motions[1], 0)
    low, high = posed.min(0), posed.max(0)
    centre, fov = (low + high) / 2, 30.0
    extent = max(high[1] - low[1], (high[0] - low[0]) * VIEW_SIZE[1] / VIEW_SIZE[0])
    distance = 1.2 * extent / 2 / np.tan(np.radians(fov / 2))
    return float(centre[0]), float(centre[1]), float(high[2] + distance), fov


def our_unlit_render(avatar, rig, motion: Motion, camera, flip_v: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Our render (core.export.texture_render) of the textured rig at keyframe 0 of ``motion`` from
    ``camera``: (H, W, 3) colour 0..255 and (H, W) silhouette; ``flip_v`` reads the texture upside down."""
    from core.export.appearance import TexturedMesh
    from core.export.texture_render import pinhole_ray_table, render_texture

    posed = fast_mesh(avatar, rig, motion, 0)
    in_camera = (posed - np.array(camera[:3])) * np.array([1.0, -1.0, -1.0])  # y up, −z ahead → y down, z ahead
    uv = np.stack([rig.uv[:, 0], 1 - rig.uv[:, 1]], 1) if flip_v else rig.uv
    mesh = TexturedMesh(in_camera, rig.faces, np.arange(len(posed)), uv, rig.faces, rig.texture)
    return render_texture(mesh, in_camera, pinhole_ray_table(camera[3], *VIEW_SIZE))


def colour_difference(theirs: np.ndarray, ours: np.ndarray, silhouette: np.ndarray) -> np.ndarray:
    """(3,) median |difference| per channel inside ``silhouette`` less 2 px (antialiased edges left out)."""
    from scipy import ndimage

    inside = ndimage.binary_erosion(silhouette, iterations=2)
    return np.median(np.abs(theirs[inside].astype(float) - ours[inside]), axis=0)


def three_js_unlit(glb: Path, camera, node_tools: Path, out: Path) -> np.ndarray:
    """(H, W, 3) RGB three.js's unlit render of keyframe 0 of the arm raises from ``camera``."""
    if shutil.which("chromium") is None:
        pytest.skip("Chromium is not installed (Debian: apt-get install chromium)")
    result = subprocess.run([sys.executable, str(node_tools / "check.py"), str(glb), "--clip", "arm_raises",
                             "--frame", "0", "--unlit", "--camera=" + ",".join(map(str, camera)),
                             "--size", ",".join(map(str, VIEW_SIZE)), "--out", str(out)],
                            capture_output=True, text=True, timeout=HANG_GUARD_S)
    assert result.returncode == 0, result.stderr + result.stdout
    return cv2.cvtColor(cv2.imread(str(out / "frame_0.png")), cv2.COLOR_BGR2RGB)


def test_three_js_renders_the_texture_like_our_render(textured_export, avatar, textured_rig, motions, view_camera,
                                                      node_tools, tmp_path):
    three = three_js_unlit(textured_export, view_camera, node_tools, tmp_path)
    ours, silhouette = our_unlit_render(avatar, textured_rig, motions[1], view_camera)
    assert silhouette.mean() > 0.2
    assert np.all(colour_difference(three, ours, silhouette) <= COLOUR_TOLERANCE)
    flipped, _ = our_unlit_render(avatar, textured_rig, motions[1], view_camera, flip_v=True)
    assert colour_difference(three, flipped, silhouette).max() > 4 * COLOUR_TOLERANCE  # the check can tell


def test_three_js_without_the_texture_fails_the_colour_check(avatar, textured_rig, rig, motions, view_camera,
                                                             node_tools, tmp_path):
    plain = export_glb(avatar, tmp_path / "plain.glb", motions, rig=rig)
    three = three_js_unlit(plain, view_camera, node_tools, tmp_path)
    ours, silhouette = our_unlit_render(avatar, textured_rig, motions[1], view_camera)
    assert colour_difference(three, ours, silhouette).max() > 4 * COLOUR_TOLERANCE


def test_blender_renders_the_texture_like_our_render(blender_compare, textured_export, avatar, textured_rig, motions,
                                                     view_camera, tmp_path):
    script = BLENDER_COMPARE.parent / "blender_texture_check.py"
    result = subprocess.run([str(blender_compare.find_blender_python()), str(script), str(textured_export),
                             "--render", str(tmp_path / "blender.png"), "--clip", "arm_raises", "--keyframe", "0",
                             "--camera=" + ",".join(map(str, view_camera)), "--size", ",".join(map(str, VIEW_SIZE))],
                            capture_output=True, text=True, timeout=HANG_GUARD_S)
    assert result.returncode == 0, result.stderr + result.stdout
    rendered = cv2.imread(str(tmp_path / "blender.png"), cv2.IMREAD_UNCHANGED)
    blender, alpha = cv2.cvtColor(rendered[..., :3], cv2.COLOR_BGR2RGB), rendered[..., 3] > 127
    ours, silhouette = our_unlit_render(avatar, textured_rig, motions[1], view_camera)
    assert (alpha != silhouette).mean() < 0.01  # the same pose, seen by the same camera
    assert np.all(colour_difference(blender, ours, silhouette) <= COLOUR_TOLERANCE)
