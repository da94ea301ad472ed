"""Import a textured ``.glb`` with Blender's glTF importer and say what Blender made of its colour.

    .venv-blender/bin/python scripts/blender_texture_check.py AVATAR.glb
    .venv-blender/bin/python scripts/blender_texture_check.py AVATAR.glb --render OUT.png \\
        --clip arm_raises --keyframe 0 --camera X,Y,Z,FOV --size W,H

Prints JSON: per material whether the Principled BSDF's Base Color is driven by an Image
Texture node, that image's size, its mean colour, and the mesh's UV layers. Exit code 0 when
the skinned mesh's material takes its base colour from the embedded image, 1 when not,
2 when Blender cannot run or import the file.

With ``--render`` it also poses the file at a keyframe of a clip (as ``blender_check.py``
does) and renders it unlit with Cycles on the CPU into ``OUT.png`` (RGBA, 8-bit sRGB, alpha
0 off the mesh): whatever the importer wired into each material's Base Color is fed to an
Emission shader instead (no light, no bounces; the Standard view transform, so a texel's sRGB
value comes out as it went in), seen from a pinhole camera at glTF world point X,Y,Z (metres)
looking along glTF's −z with y up, vertical field of view FOV degrees, W×H pixels.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import blender_check  # noqa: E402  (the sibling script: import, posing)

RENDER_SAMPLES = 16
"""Cycles samples per pixel: only the silhouette's pixels need more than one."""


def describe_colour(bpy, np) -> tuple[dict, bool]:
    """The report of the module doc, and whether a material takes its base colour from an image."""
    report, textured = {"materials": [], "uv_layers": []}, False
    for obj in bpy.data.objects:
        if obj.type == "MESH":
            report["uv_layers"] += [layer.name for layer in obj.data.uv_layers]
    for material in bpy.data.materials:
        if not material.use_nodes:
            continue
        bsdf = next((n for n in material.node_tree.nodes if n.type == "BSDF_PRINCIPLED"), None)
        entry = {"name": material.name, "base_color_image": None}
        if bsdf is not None and bsdf.inputs["Base Color"].is_linked:
            node = bsdf.inputs["Base Color"].links[0].from_node
            if node.type == "TEX_IMAGE" and node.image is not None:
                pixels = np.array(node.image.pixels[:]).reshape(-1, 4)[:, :3]
                entry["base_color_image"] = {"size": list(node.image.size),
                                             "mean_rgb": (pixels.mean(0) * 255).round(1).tolist()}
                textured = True
        report["materials"].append(entry)
    return report, textured and bool(report["uv_layers"])


def emit_base_colour(material) -> None:
    """Make ``material`` show its Principled BSDF's Base Color (texture or constant) unlit: an
    Emission shader of strength 1 takes that input and drives the material output."""
    nodes, links = material.node_tree.nodes, material.node_tree.links
    bsdf = next((n for n in nodes if n.type == "BSDF_PRINCIPLED"), None)
    output = next((n for n in nodes if n.type == "OUTPUT_MATERIAL"), None)
    if bsdf is None or output is None:
        return
    emission = nodes.new("ShaderNodeEmission")
    emission.inputs["Strength"].default_value = 1.0
    base = bsdf.inputs["Base Color"]
    if base.is_linked:
        links.new(base.links[0].from_socket, emission.inputs["Color"])
    else:
        emission.inputs["Color"].default_value = base.default_value
    links.new(emission.outputs["Emission"], output.inputs["Surface"])


def add_camera(bpy, camera: list[float], size: tuple[int, int]) -> None:
    """The scene's camera: at glTF point (x, y, z), i.e. Blender's (x, −z, y), looking along glTF
    −z (Blender +y: a camera's −z turned 90° about x), vertical field of view ``fov`` degrees."""
    x, y, z, fov = camera
    data = bpy.data.cameras.new("check")
    data.sensor_fit = "VERTICAL"
    data.angle_y = math.radians(fov)
    data.clip_start, data.clip_end = 0.01, 100.0
    obj = bpy.data.objects.new("check", data)
    bpy.context.scene.collection.objects.link(obj)
    obj.location = (x, -z, y)
    obj.rotation_euler = (math.pi / 2, 0.0, 0.0)
    scene = bpy.context.scene
    scene.camera = obj
    scene.render.resolution_x, scene.render.resolution_y = size
    scene.render.resolution_percentage = 100


def render_unlit(bpy, out: Path) -> None:
    """Cycles on the CPU, emission only, into ``out`` (see the module doc)."""
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = RENDER_SAMPLES
    scene.cycles.use_denoising = False
    scene.cycles.max_bounces = 0
    scene.cycles.pixel_filter_type = "BOX"
    scene.render.film_transparent = True
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure, scene.view_settings.gamma = 0.0, 1.0
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGBA"
    scene.render.image_settings.color_depth = "8"
    scene.render.filepath = str(out)
    bpy.ops.render.render(write_still=True)


def pose_at(bpy, glb: Path, clip: str, keyframe: int) -> None:
    """Play ``clip`` and set the scene to its ``keyframe`` (the skinned mesh posed as Blender plays it)."""
    document, binary = blender_check.read_glb(glb)
    index = blender_check.find_clip(document, clip)
    times = blender_check.keyframe_times(document, binary, index)
    if not 0 <= keyframe < len(times):
        raise blender_check.BlenderCheckError(f"the clip has keyframes 0 to {len(times) - 1}, not {keyframe}.")
    mesh_object = blender_check.skinned_mesh(bpy)
    blender_check.play_clip(bpy, mesh_object, document["animations"][index].get("name", ""),
                            document["meshes"][0].get("weights", []))
    frame = blender_check.blender_frame(bpy, float(times[keyframe]))
    bpy.context.scene.frame_set(int(math.floor(frame)), subframe=frame - math.floor(frame))


def run(args: argparse.Namespace) -> int:
    import bpy
    import numpy as np

    blender_check.import_glb(bpy, args.glb, blender_check.IMPORT_OPTIONS)
    report, textured = describe_colour(bpy, np)
    if args.render:
        pose_at(bpy, args.glb, args.clip, args.keyframe)
        for material in bpy.data.materials:
            if material.use_nodes:
                emit_base_colour(material)
        add_camera(bpy, [float(value) for value in args.camera.split(",")],
                   tuple(int(value) for value in args.size.split(",")))
        render_unlit(bpy, args.render)
        report["render"] = str(args.render)
    print(json.dumps(report, indent=2))
    return 0 if textured else 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("glb", type=Path)
    parser.add_argument("--render", type=Path, help="render the posed file unlit into this PNG")
    parser.add_argument("--clip", default="0", help="animation index or name")
    parser.add_argument("--keyframe", type=int, default=0)
    parser.add_argument("--camera", default="0,1,4,30", help="X,Y,Z,FOV (glTF world metres; degrees)")
    parser.add_argument("--size", default="240,320", help="WIDTH,HEIGHT, pixels")
    args = parser.parse_args(argv)
    try:
        import bpy  # noqa: F401
    except ImportError:
        print("blender_texture_check.py needs bpy (run it with .venv-blender/bin/python)", file=sys.stderr)
        return 2
    try:
        return run(args)
    except blender_check.BlenderCheckError as error:
        print(f"blender_texture_check.py: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
