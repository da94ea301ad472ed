"""Import a textured ``.glb`` with Blender's glTF importer and say what Blender made of its colour.

    .venv-blender/bin/python scripts/blender_texture_check.py AVATAR.glb

Prints JSON: per material whether the Principled BSDF's Base Color is driven by an Image
Texture node, that image's size, its mean colour, and the mesh's UV layers. Exit code 0 when
the skinned mesh's material takes its base colour from the embedded image, 1 when not,
2 when Blender cannot run or import the file. Renders nothing (a CPU render takes minutes).
"""

from __future__ import annotations

import json
import sys


def main() -> int:
    try:
        import bpy
        import numpy as np
    except ImportError:
        print("blender_texture_check.py needs bpy (run it with .venv-blender/bin/python)", file=sys.stderr)
        return 2
    if len(sys.argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    bpy.ops.wm.read_factory_settings(use_empty=True)
    try:
        bpy.ops.import_scene.gltf(filepath=sys.argv[1])
    except RuntimeError as error:
        print(f"Blender could not import {sys.argv[1]}: {error}", file=sys.stderr)
        return 2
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
    print(json.dumps(report, indent=2))
    return 0 if textured and report["uv_layers"] else 1


if __name__ == "__main__":
    sys.exit(main())
