"""Rigged glTF 2.0 export of an avatar (``.glb``), and the canonical mesh as PLY/OBJ.

The ``.glb`` holds the avatar's :class:`core.avatar.rig.Rig`: the canonical mesh (metres, y up,
facing +z: glTF's own frame) with ``JOINTS_0``/``WEIGHTS_0`` from the learned skinning
field, the 24-joint skeleton of :mod:`core.body.skeleton` as a node hierarchy whose rest pose is
the canonical Da-pose, and one animation per motion. A viewer's skinning then reproduces
:func:`core.avatar.rig.skin` with :func:`core.avatar.rig.pose_transforms` exactly:

* node j's local transform is ``[R_j | o_j]``: ``R_j`` the bind-relative local rotation
  (:func:`core.body.skeleton.bind_local_rotations`), ``o_j`` the bind offset from its parent
  (root: the motion's translation plus the bind pelvis), as in
  :meth:`core.body.body.BodyModel.skinning_transforms`;
* its inverse bind matrix is the inverse of its world transform in the Da-pose, so the
  joint matrix ``world_j(pose) · IBM_j`` is the avatar's canonical → posed transform.

A *baked* motion also carries the pose-dependent shape (the point of PINA): for up to
``max_targets`` frames of it, the rig's canonical vertices are moved onto that frame's
pose-conditioned zero level set by Newton steps ``v ← v − f ∇f / |∇f|²``; each frame's
displacements become one morph target, and the clip animates the mesh's morph weights so
that frame k shows its own target, blended linearly between kept frames. A baked clip also
carries fast mode's gravity drape of a loose garment (:mod:`core.avatar.drape`), turned into
canonical displacements; an unbaked clip is plain skinning, without it.

The targets are stored small with the ratified extension ``KHR_mesh_quantization`` (declared
used and required): each displacement component as a normalized ``SHORT``, ``f = c / 32767``
metres. The extension expects morph deltas to share the base positions' dequantisation
transform; the base ``POSITION`` stays ``FLOAT`` in metres (identity transform), so the
deltas are metres directly: range ±1 m (the pose-dependent shape moves a vertex at most
``NEWTON_STEPS · MAX_NEWTON_STEP_M`` = 0.1 m, a skirt's drape tens of centimetres),
step 30.5 µm, error at most 15.3 µm. Each
element is padded to 8 bytes (the 4-byte alignment of vertex attributes): 8 bytes per
vertex and target instead of 12 for ``FLOAT``, and no sparse indices (nearly every vertex
moves).

Every file is written under a temporary name beside its destination and renamed when
complete. :func:`read_posed_vertices` evaluates a written file the way a viewer does (the
reference the tests and ``scripts/gltf_view`` compare against).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pygltflib
import torch
import trimesh
from scipy.spatial.transform import Rotation

from core.avatar.drape import Drape, canonical_offsets, drape, garment_drape
from core.avatar.rig import Rig, blended_transforms, pose_transforms, rig_avatar
from core.body import skeleton
from core.files import write_atomic, write_problem
from core.model.compute import cpu_compute
from core.motion.gltf_read import read_accessor
from core.motion.motion import Motion

GLTF_INFLUENCES = 4  # JOINTS_0/WEIGHTS_0 hold four joints per vertex
DEFAULT_MAX_TARGETS = 30  # morph targets of a baked motion (frames subsampled to this many)
NEWTON_STEPS = 2
MAX_NEWTON_STEP_M = 0.05  # a step longer than this is shortened (far from the surface Newton misleads)
MESH_QUANTIZATION = "KHR_mesh_quantization"  # glTF extension allowing SHORT morph-target deltas
SHORT_MAX = 32767  # KHR_mesh_quantization's normalized SHORT: f = max(c / 32767, -1), c = round(f * 32767)
QUANTIZED_VEC3_STRIDE = 8  # bytes per quantized VEC3 SHORT element: 6 padded to a multiple of 4
MESH_SUFFIXES = (".ply", ".obj")
_SKIN_COLOUR = (0.80, 0.66, 0.58, 1.0)  # base colour of the material, linear RGBA
# The skin's extras name the rest pose (24×3 axis-angle, T-pose zero) so that the file re-imported
# as a motion (core.motion.gltf_motion) retargets exactly, twist included.
REST_POSE_EXTRA = "pina_rest_pose"

Progress = Callable[[float, str], None]


class ExportError(Exception):
    """An export that cannot be written (unwritable path, unknown file type); one sentence."""


class ExportCancelled(Exception):
    """``should_stop()`` asked the export to stop; nothing was written."""


# ----------------------------------------------------------------------- public API
def export_glb(avatar, path: str | Path, motions: Sequence[Motion] = (), *, baked: Motion | None = None,
               resolution: int = 256, rig: Rig | None = None, progress: Progress | None = None,
               should_stop: Callable[[], bool] | None = None,
               max_targets: int = DEFAULT_MAX_TARGETS) -> Path:
    """Write the rigged avatar with one animation per motion to a ``.glb`` at ``path``.

    ``baked`` (one of ``motions`` or another) adds its pose-dependent shape as morph targets
    driven by its clip. ``rig`` skips extracting the canonical mesh at ``resolution``.
    ``progress(fraction 0..1, stage text)`` is called between stages; ``should_stop()``
    polled between stages and baked frames raises :class:`ExportCancelled`. Raises
    :class:`ExportError` for a path that cannot be written. Returns the path written.
    """
    path = Path(path)
    check_writable(path)
    report = progress or (lambda fraction, text: None)
    stopped = should_stop or (lambda: False)
    mesh_end = 0.3 if rig is None else 0.0
    bake_end = 0.9 if baked is not None else mesh_end
    clips = _clip_list(motions, baked)
    _raise_if(stopped)
    if rig is None:
        report(0.0, "meshing the canonical surface")
        rig = rig_avatar(avatar, resolution)
    targets = None
    if baked is not None:
        targets = bake_morph_targets(avatar, rig, baked, max_targets, stopped,
                                     lambda done: report(mesh_end + (bake_end - mesh_end) * done, "baking shapes"))
    _raise_if(stopped)
    report(bake_end, "writing the glTF file")
    data = _build_glb(avatar, rig, clips, baked, targets)
    _write_atomic(path, data)
    report(1.0, "done")
    return path


def export_mesh(mesh_or_rig: trimesh.Trimesh | Rig, path: str | Path) -> Path:
    """Write a canonical mesh (a trimesh or a :class:`Rig`'s) as ``.ply`` or ``.obj`` (by suffix)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise ExportError(f"{path}: a mesh is written as .ply or .obj, not {suffix or 'a file without suffix'}.")
    check_writable(path)
    if isinstance(mesh_or_rig, Rig):
        mesh = trimesh.Trimesh(mesh_or_rig.vertices, mesh_or_rig.faces, vertex_normals=mesh_or_rig.normals,
                               process=False)
    else:
        mesh = mesh_or_rig
    _write_atomic(path, mesh.export(file_type=suffix[1:]))  # type: ignore[arg-type]  # .ply/.obj: bytes or str
    return path


# ----------------------------------------------------------------------- skeleton
def joint_local_transforms(avatar, poses: np.ndarray | torch.Tensor, trans: np.ndarray) -> np.ndarray:
    """(N, 24, 3) poses and (N, 3) translations (metres) → (N, 24, 4, 4) float64 node-local
    transforms ``[R_j | o_j]`` of the avatar's skeleton (see the module doc)."""
    poses = torch.as_tensor(np.asarray(poses), dtype=torch.float64).reshape(-1, skeleton.NUM_JOINTS, 3)
    corrections = avatar.body_model.tpose_corrections.detach().cpu().double()
    rotations = skeleton.bind_local_rotations(skeleton.axis_angle_to_matrix(poses), corrections).numpy()
    bind = avatar.model.bind_joints.detach().cpu().double().numpy()
    offsets = np.repeat((bind - bind[[max(p, 0) for p in skeleton.PARENTS]])[None], len(poses), axis=0)
    offsets[:, 0] = np.asarray(trans, dtype=np.float64).reshape(-1, 3) + bind[0]
    local = np.tile(np.eye(4), (len(poses), skeleton.NUM_JOINTS, 1, 1))
    local[..., :3, :3] = rotations
    local[..., :3, 3] = offsets
    return local


def world_transforms(local: np.ndarray) -> np.ndarray:
    """(N, 24, 4, 4) node-local transforms → (N, 24, 4, 4) world transforms (parents first)."""
    world = local.copy()
    for joint in range(1, skeleton.NUM_JOINTS):
        world[:, joint] = world[:, skeleton.PARENTS[joint]] @ local[:, joint]
    return world


def rest_local_transforms(avatar) -> np.ndarray:
    """(24, 4, 4) node-local transforms of the rest pose: the canonical Da-pose at the origin."""
    return joint_local_transforms(avatar, skeleton.canonical_pose().numpy()[None], np.zeros((1, 3)))[0]


# ----------------------------------------------------------------------- baking
def baked_frames(num_frames: int, max_targets: int) -> np.ndarray:
    """Indices of the frames of a motion that get a morph target: all, or ``max_targets``
    spread evenly (first and last included)."""
    if max_targets < 1:
        raise ExportError(f"a baked motion needs at least one morph target, not {max_targets}.")
    return np.unique(np.linspace(0, num_frames - 1, min(num_frames, max_targets)).round().astype(int))


def bake_morph_targets(avatar, rig: Rig, motion: Motion, max_targets: int = DEFAULT_MAX_TARGETS,
                       should_stop: Callable[[], bool] | None = None,
                       progress: Callable[[float], None] | None = None) -> dict[int, np.ndarray]:
    """Frame index → (V, 3) float32 canonical displacements (metres) that move the rig's vertices
    onto that frame's pose-conditioned surface, and then by the frame's gravity drape of a loose
    garment (:func:`draped_offsets`), for the frames :func:`baked_frames` keeps."""
    targets = {}
    frames = baked_frames(motion.num_frames, max_targets)
    garment = garment_drape(avatar, rig.vertices)
    for done, frame in enumerate(frames):
        _raise_if(should_stop or (lambda: False))
        pose = torch.as_tensor(motion.poses[frame], dtype=torch.float32, device=avatar.device)
        projected = _project_to_surface(avatar, rig.vertices, pose)
        transforms = pose_transforms(avatar, motion.poses[frame : frame + 1], motion.trans[frame : frame + 1])
        targets[int(frame)] = projected - rig.vertices + draped_offsets(rig, garment, projected, transforms)
        if progress is not None:
            progress((done + 1) / len(frames))
    return targets


def draped_offsets(rig: Rig, garment: Drape, vertices: np.ndarray, transforms: torch.Tensor) -> np.ndarray:
    """(V, 3) float32 canonical displacements that the rig's skinning under (1, 24, 4, 4)
    ``transforms`` turns into the drape (:func:`core.avatar.drape.drape`) of its vertices at
    ``vertices`` (V, 3): what fast mode adds after skinning, as a morph target before it."""
    with torch.no_grad():
        blended = blended_transforms(rig, transforms)[0]
        points = torch.as_tensor(vertices, dtype=blended.dtype, device=blended.device)
        skinned = (blended[:, :, :3] @ points[:, :, None])[..., 0] + blended[:, :, 3]
        draped = drape(garment, skinned[None], transforms)[0]
        return canonical_offsets(blended, skinned, draped).cpu().numpy().astype(np.float32)


def _project_to_surface(avatar, vertices: np.ndarray, pose: torch.Tensor) -> np.ndarray:
    """(V, 3) canonical points moved by :data:`NEWTON_STEPS` Newton steps onto the zero level set
    of the SDF conditioned on ``pose`` (24, 3); each step at most :data:`MAX_NEWTON_STEP_M`."""
    condition = avatar.pose_condition(pose[None])
    points = torch.as_tensor(vertices, dtype=torch.float32, device=avatar.device)
    with cpu_compute(avatar.device, avatar.config.threads):
        chunks = [_newton_chunk(avatar.model.sdf, chunk, condition) for chunk in points.split(65536)]
    return torch.cat(chunks).cpu().numpy()


def _newton_chunk(sdf_network, points: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
    for _ in range(NEWTON_STEPS):
        sdf, gradient = sdf_network.gradient(points, condition, create_graph=False)
        step = sdf[:, None] * gradient / (gradient ** 2).sum(-1, keepdim=True).clamp_min(1e-8)
        length = step.norm(dim=-1, keepdim=True)
        points = points - step * (MAX_NEWTON_STEP_M / length.clamp_min(MAX_NEWTON_STEP_M))
    return points.detach()


# ----------------------------------------------------------------------- glTF assembly
class _GlbBuilder:
    """Accumulates accessors in one binary buffer and the glTF JSON that describes them."""

    _COMPONENT_TYPES = {np.dtype(np.float32): pygltflib.FLOAT, np.dtype(np.uint8): pygltflib.UNSIGNED_BYTE,
                        np.dtype(np.int16): pygltflib.SHORT, np.dtype(np.uint16): pygltflib.UNSIGNED_SHORT,
                        np.dtype(np.uint32): pygltflib.UNSIGNED_INT}
    _TYPES = {1: pygltflib.SCALAR, 2: pygltflib.VEC2, 3: pygltflib.VEC3, 4: pygltflib.VEC4, 16: pygltflib.MAT4}

    def __init__(self) -> None:
        self.gltf = pygltflib.GLTF2(asset=pygltflib.Asset(version="2.0", generator="PINA Studio"))
        self.blob = bytearray()

    def buffer_view(self, array: np.ndarray, target: int | None = None, byte_stride: int | None = None) -> int:
        """A buffer view of ``array``'s bytes, 4-byte aligned; tightly packed unless ``byte_stride``."""
        self.blob.extend(b"\0" * (-len(self.blob) % 4))
        data = np.ascontiguousarray(array).tobytes()
        self.gltf.bufferViews.append(pygltflib.BufferView(buffer=0, byteOffset=len(self.blob), byteLength=len(data),
                                                          byteStride=byte_stride, target=target))
        self.blob.extend(data)
        return len(self.gltf.bufferViews) - 1

    def accessor(self, array: np.ndarray, target: int | None = None, bounds: bool = False) -> int:
        """An accessor for (count,) or (count, width) ``array`` (MAT4: (count, 16) column-major)."""
        array = np.asarray(array)
        width = 1 if array.ndim == 1 else array.shape[1]
        accessor = pygltflib.Accessor(bufferView=self.buffer_view(array, target), byteOffset=0,
                                      componentType=self._COMPONENT_TYPES[array.dtype], count=len(array),
                                      type=self._TYPES[width])
        if bounds:
            accessor.min, accessor.max = _bounds(array)
        return self._append_accessor(accessor)

    def quantized_vec3(self, values: np.ndarray) -> int:
        """A normalized SHORT VEC3 vertex accessor of (V, 3) ``values`` in [-1, 1] (see
        :func:`quantize_normalized_short`), elements padded to :data:`QUANTIZED_VEC3_STRIDE` bytes;
        declares :data:`MESH_QUANTIZATION`, which a reader then needs."""
        shorts = quantize_normalized_short(values)
        padded = np.pad(shorts, ((0, 0), (0, QUANTIZED_VEC3_STRIDE // shorts.itemsize - 3)))
        accessor = pygltflib.Accessor(
            bufferView=self.buffer_view(padded, pygltflib.ARRAY_BUFFER, byte_stride=QUANTIZED_VEC3_STRIDE),
            byteOffset=0, componentType=pygltflib.SHORT, normalized=True, count=len(shorts), type=pygltflib.VEC3)
        accessor.min, accessor.max = _bounds(shorts)  # glTF bounds are of the stored integers
        self._require(MESH_QUANTIZATION)
        return self._append_accessor(accessor)

    def _require(self, extension: str) -> None:
        """List ``extension`` as used and required (once)."""
        for declared in (self.gltf.extensionsUsed, self.gltf.extensionsRequired):
            if extension not in declared:
                declared.append(extension)

    def _append_accessor(self, accessor: pygltflib.Accessor) -> int:
        self.gltf.accessors.append(accessor)
        return len(self.gltf.accessors) - 1

    def to_bytes(self) -> bytes:
        self.gltf.buffers = [pygltflib.Buffer(byteLength=len(self.blob))]
        self.gltf.set_binary_blob(bytes(self.blob))
        return b"".join(self.gltf.save_to_bytes())


def _bounds(array: np.ndarray) -> tuple[list, list]:
    """Per-component (min, max) lists of an accessor's data, as JSON numbers."""
    rows = array.reshape(len(array), -1)
    return rows.min(0).tolist(), rows.max(0).tolist()


def _build_glb(avatar, rig: Rig, clips: Sequence[Motion], baked: Motion | None,
               targets: dict[int, np.ndarray] | None) -> bytes:
    """The whole ``.glb`` file: scene, skinned mesh, skeleton, animations."""
    builder = _GlbBuilder()
    gltf = builder.gltf
    gltf.materials.append(_material(builder, rig))
    gltf.meshes.append(_mesh(builder, rig, targets))
    gltf.nodes.append(pygltflib.Node(name="avatar", mesh=0, skin=0))
    gltf.nodes.extend(_joint_nodes(rest_local_transforms(avatar)))
    inverse_bind = np.linalg.inv(world_transforms(rest_local_transforms(avatar)[None])[0])
    gltf.skins.append(pygltflib.Skin(
        name="skeleton", joints=[_joint_node(j) for j in range(skeleton.NUM_JOINTS)], skeleton=_joint_node(0),
        inverseBindMatrices=builder.accessor(_column_major(inverse_bind)),
        extras={REST_POSE_EXTRA: skeleton.canonical_pose().tolist()}))
    gltf.scenes.append(pygltflib.Scene(name="avatar", nodes=[0, _joint_node(0)]))
    gltf.scene = 0
    for name, motion in zip(_unique_names(clips), clips):
        gltf.animations.append(_animation(builder, avatar, motion, name,
                                          targets if motion is baked else None))
    return builder.to_bytes()


def _material(builder: _GlbBuilder, rig: Rig) -> pygltflib.Material:
    """PBR material: the baked texture as ``baseColorTexture`` (embedded JPEG, mipmapped sampler)
    for a textured rig, else a plain skin colour."""
    if rig.texture is None:
        return pygltflib.Material(name="skin", pbrMetallicRoughness=pygltflib.PbrMetallicRoughness(
            baseColorFactor=list(_SKIN_COLOUR), metallicFactor=0.0, roughnessFactor=0.8))
    from core.export.appearance import texture_jpeg

    gltf = builder.gltf
    jpeg = np.frombuffer(texture_jpeg(rig.texture), np.uint8)
    gltf.images.append(pygltflib.Image(name="albedo", mimeType="image/jpeg", bufferView=builder.buffer_view(jpeg)))
    gltf.samplers.append(pygltflib.Sampler(magFilter=pygltflib.LINEAR, minFilter=pygltflib.LINEAR_MIPMAP_LINEAR,
                                           wrapS=pygltflib.CLAMP_TO_EDGE, wrapT=pygltflib.CLAMP_TO_EDGE))
    gltf.textures.append(pygltflib.Texture(sampler=0, source=0, name="albedo"))
    return pygltflib.Material(name="albedo", pbrMetallicRoughness=pygltflib.PbrMetallicRoughness(
        baseColorTexture=pygltflib.TextureInfo(index=0, texCoord=0), metallicFactor=0.0, roughnessFactor=0.85))


def _joint_node(joint: int) -> int:
    """Node index of a joint: node 0 is the mesh, joints follow in :data:`skeleton.JOINT_NAMES` order."""
    return joint + 1


def _joint_nodes(rest_local: np.ndarray) -> list[pygltflib.Node]:
    """The 24 joint nodes with their rest (Da-pose) translation and rotation."""
    rotations = _quaternions(rest_local[None, :, :3, :3])[0]
    nodes = []
    for joint, name in enumerate(skeleton.JOINT_NAMES):
        children = [_joint_node(child) for child, parent in enumerate(skeleton.PARENTS) if parent == joint]
        nodes.append(pygltflib.Node(name=name, children=children, translation=rest_local[joint, :3, 3].tolist(),
                                    rotation=rotations[joint].tolist()))
    return nodes


def _mesh(builder: _GlbBuilder, rig: Rig, targets: dict[int, np.ndarray] | None) -> pygltflib.Mesh:
    """The skinned primitive (positions, normals, top-4 joints and weights, morph targets)."""
    joints, weights = gltf_influences(rig)
    index_type = np.uint16 if rig.num_vertices < np.iinfo(np.uint16).max else np.uint32
    attributes = pygltflib.Attributes(
        POSITION=builder.accessor(rig.vertices.astype(np.float32), pygltflib.ARRAY_BUFFER, bounds=True),
        NORMAL=builder.accessor(_unit(rig.normals), pygltflib.ARRAY_BUFFER),
        JOINTS_0=builder.accessor(joints, pygltflib.ARRAY_BUFFER),
        WEIGHTS_0=builder.accessor(weights, pygltflib.ARRAY_BUFFER))
    if rig.uv is not None:  # glTF's texture origin is the image's top-left: t = 1 - v
        texcoord = np.stack([rig.uv[:, 0], 1.0 - rig.uv[:, 1]], axis=1).astype(np.float32)
        attributes.TEXCOORD_0 = builder.accessor(texcoord, pygltflib.ARRAY_BUFFER)
    primitive = pygltflib.Primitive(
        attributes=attributes, material=0, mode=pygltflib.TRIANGLES,
        indices=builder.accessor(rig.faces.reshape(-1).astype(index_type), pygltflib.ELEMENT_ARRAY_BUFFER))
    mesh = pygltflib.Mesh(name="avatar", primitives=[primitive])
    if targets:
        primitive.targets = [{"POSITION": builder.quantized_vec3(delta)} for delta in targets.values()]
        mesh.weights = [0.0] * len(targets)
        mesh.extras = {"targetNames": [f"frame {frame}" for frame in targets]}
    return mesh


def gltf_influences(rig: Rig) -> tuple[np.ndarray, np.ndarray]:
    """(V, 4) uint8 joints and (V, 4) float32 weights summing to 1: the rig's largest four
    influences renormalised, joint 0 wherever a weight is 0 (the validator asks for that)."""
    order = np.argsort(-rig.weights, axis=1, kind="stable")[:, :GLTF_INFLUENCES]
    weights = np.take_along_axis(rig.weights, order, 1).astype(np.float64)
    joints = np.take_along_axis(rig.joints, order, 1)
    missing = GLTF_INFLUENCES - weights.shape[1]
    weights = np.pad(weights, ((0, 0), (0, missing)))
    joints = np.pad(joints, ((0, 0), (0, missing)))
    weights = weights / weights.sum(1, keepdims=True)
    joints[weights == 0] = 0
    return joints.astype(np.uint8), weights.astype(np.float32)


def _unit(vectors: np.ndarray) -> np.ndarray:
    """(V, 3) float32 unit vectors (a zero vector becomes +y)."""
    vectors = np.asarray(vectors, dtype=np.float64)
    length = np.linalg.norm(vectors, axis=1, keepdims=True)
    return np.where(length > 1e-12, vectors / np.maximum(length, 1e-12), [0.0, 1.0, 0.0]).astype(np.float32)


def quantize_normalized_short(values: np.ndarray) -> np.ndarray:
    """(N, k) values in [-1, 1] → (N, k) int16 ``round(f · 32767)``, the encoding that
    ``KHR_mesh_quantization`` prescribes for normalized SHORT (error at most 1/65534).
    Raises ``ValueError`` for a value outside [-1, 1], which that encoding cannot carry."""
    values = np.asarray(values, dtype=np.float64)
    if values.size and np.abs(values).max() > 1.0:
        raise ValueError(f"a normalized SHORT holds values in [-1, 1], not {np.abs(values).max():.3g}")
    return np.round(values * SHORT_MAX).astype(np.int16)


def _animation(builder: _GlbBuilder, avatar, motion: Motion, name: str,
               targets: dict[int, np.ndarray] | None) -> pygltflib.Animation:
    """One clip: a rotation channel per joint, the root's translation, morph weights if baked."""
    local = joint_local_transforms(avatar, motion.poses, motion.trans)
    times = builder.accessor((np.arange(motion.num_frames) / motion.fps).astype(np.float32), bounds=True)
    rotations = _quaternions(local[..., :3, :3])
    animation = pygltflib.Animation(name=name)
    for joint in range(skeleton.NUM_JOINTS):
        _add_channel(builder, animation, times, rotations[:, joint], _joint_node(joint), "rotation")
    _add_channel(builder, animation, times, local[:, 0, :3, 3], _joint_node(0), "translation")
    if targets:
        frames = np.array(list(targets))
        weight_times = builder.accessor((frames / motion.fps).astype(np.float32), bounds=True)
        _add_channel(builder, animation, weight_times, np.eye(len(frames)).reshape(-1), 0, "weights")
    return animation


def _add_channel(builder: _GlbBuilder, animation: pygltflib.Animation, times: int, values: np.ndarray,
                 node: int, path: str) -> None:
    """A LINEAR sampler over accessor ``times`` with ``values`` driving ``node``'s ``path``."""
    animation.samplers.append(pygltflib.AnimationSampler(
        input=times, output=builder.accessor(values.astype(np.float32)), interpolation=pygltflib.ANIM_LINEAR))
    animation.channels.append(pygltflib.AnimationChannel(
        sampler=len(animation.samplers) - 1, target=pygltflib.AnimationChannelTarget(node=node, path=path)))


def _quaternions(rotations: np.ndarray) -> np.ndarray:
    """(N, J, 3, 3) rotations → (N, J, 4) unit quaternions (x, y, z, w), sign-continuous over N so
    that linear interpolation between keyframes turns the short way."""
    quaternions = Rotation.from_matrix(rotations.reshape(-1, 3, 3)).as_quat().reshape(*rotations.shape[:2], 4)
    for frame in range(1, len(quaternions)):
        flip = (quaternions[frame] * quaternions[frame - 1]).sum(-1) < 0
        quaternions[frame, flip] *= -1
    return quaternions


def _column_major(matrices: np.ndarray) -> np.ndarray:
    """(N, 4, 4) matrices → (N, 16) float32 in glTF's column-major order."""
    return matrices.transpose(0, 2, 1).reshape(len(matrices), 16).astype(np.float32)


def _clip_list(motions: Sequence[Motion], baked: Motion | None) -> list[Motion]:
    """The motions to animate: ``motions``, plus ``baked`` when it is not one of them."""
    clips = list(motions)
    if baked is not None and not any(motion is baked for motion in clips):
        clips.append(baked)
    return clips


def _unique_names(motions: Sequence[Motion]) -> list[str]:
    """Clip names: each motion's name (``motion N`` when empty), numbered when repeated."""
    names: list[str] = []
    for index, motion in enumerate(motions):
        base = motion.name or f"motion {index + 1}"
        name, count = base, 1
        while name in names:
            count += 1
            name = f"{base} {count}"
        names.append(name)
    return names


# ----------------------------------------------------------------------- files
def check_writable(path: Path) -> None:
    """Raise :class:`ExportError` before any work when ``path`` cannot be written."""
    problem = write_problem(path)
    if problem is not None:
        raise ExportError(f"{problem}.")


def _write_atomic(path: Path, data: bytes | str) -> None:
    """Write ``data`` atomically (:func:`core.files.write_atomic`); a folder that cannot be
    written is an ExportError."""
    try:
        write_atomic(path, lambda file: file.write(data.encode() if isinstance(data, str) else data))
    except OSError as error:
        raise ExportError(f"cannot write {path}: {error.strerror}.") from None


def _raise_if(should_stop: Callable[[], bool]) -> None:
    if should_stop():
        raise ExportCancelled("the export was cancelled")


# ----------------------------------------------------------------------- reading back
def read_posed_vertices(path: str | Path, animation: int | str = 0, keyframe: int = 0) -> np.ndarray:
    """(V, 3) positions of a written ``.glb``'s skinned mesh at keyframe ``keyframe`` of
    animation ``animation`` (index or name), evaluated as a viewer does: morph targets at the
    clip's weights (interpolated linearly in time), then joint matrices ``world_j · IBM_j``
    blended with ``JOINTS_0``/``WEIGHTS_0``. Reads only what :func:`export_glb` writes."""
    gltf = pygltflib.GLTF2().load(str(path))
    local, weights = _animated_state(gltf, _find_animation(gltf, animation), keyframe)
    primitive = gltf.meshes[0].primitives[0]
    vertices = read_accessor(gltf, primitive.attributes.POSITION).astype(np.float64)
    for weight, morph in zip(weights, primitive.targets or []):
        vertices = vertices + weight * read_accessor(gltf, morph["POSITION"])
    skin = gltf.skins[0]
    world = _world_matrices(gltf, local)
    inverse_bind = read_accessor(gltf, skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)
    joint_matrices = np.stack([world[node] for node in skin.joints]) @ inverse_bind
    joints = read_accessor(gltf, primitive.attributes.JOINTS_0).astype(int)
    blend = (read_accessor(gltf, primitive.attributes.WEIGHTS_0)[..., None, None] * joint_matrices[joints]).sum(1)
    return (blend[:, :3, :3] @ vertices[..., None])[..., 0] + blend[:, :3, 3]


def _animated_state(gltf: pygltflib.GLTF2, clip: pygltflib.Animation,
                    keyframe: int) -> tuple[dict[int, np.ndarray], np.ndarray]:
    """Node-local matrices (node index → 4×4) and the mesh's morph weights at ``keyframe`` of
    ``clip``, whose joint channels share one time line (the first channel's)."""
    local = {index: _node_matrix(node) for index, node in enumerate(gltf.nodes)}
    weights = np.array(gltf.meshes[0].weights or [], dtype=np.float64)
    time = read_accessor(gltf, clip.samplers[clip.channels[0].sampler].input)[keyframe]
    for channel in clip.channels:
        sampler = clip.samplers[channel.sampler]
        times = read_accessor(gltf, sampler.input)
        values = read_accessor(gltf, sampler.output).reshape(len(times), -1)
        target = channel.target
        if target.path == "weights":
            weights = np.array([np.interp(time, times, values[:, k]) for k in range(values.shape[1])])
        else:
            local[target.node] = _node_matrix(gltf.nodes[target.node], **{target.path: values[keyframe]})
    return local, weights


def _find_animation(gltf: pygltflib.GLTF2, animation: int | str) -> pygltflib.Animation:
    if isinstance(animation, str):
        names = [clip.name for clip in gltf.animations]
        if animation not in names:
            raise ExportError(f"the file has no animation {animation!r} (it has {', '.join(names)}).")
        return gltf.animations[names.index(animation)]
    return gltf.animations[animation]


def _node_matrix(node: pygltflib.Node, translation=None, rotation=None) -> np.ndarray:
    """A node's local 4×4 matrix from its TRS, with its translation or rotation overridden (animated)."""
    rotation = node.rotation if rotation is None else rotation
    translation = node.translation if translation is None else translation
    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_quat([0, 0, 0, 1] if rotation is None else rotation).as_matrix() * \
        np.asarray(node.scale or [1, 1, 1])
    matrix[:3, 3] = [0, 0, 0] if translation is None else translation
    return matrix


def _world_matrices(gltf: pygltflib.GLTF2, local: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    """World matrix of every node reachable from the scene roots."""
    world: dict[int, np.ndarray] = {}
    stack = [(root, np.eye(4)) for root in gltf.scenes[gltf.scene or 0].nodes]
    while stack:
        index, parent = stack.pop()
        world[index] = parent @ local[index]
        stack.extend((child, world[index]) for child in gltf.nodes[index].children)
    return world
