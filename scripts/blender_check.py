"""Import a USD stage into Blender (bpy) and dump evaluated world-space vertices per mesh.

Runs inside the separate Blender environment (``.venv-blender``, PyPI ``bpy``),
never in the main one::

    .venv-blender/bin/python scripts/blender_check.py STAGE --frames 1,2,5 --out verts.npz

The ``.npz`` holds, per imported mesh object and frame, ``"<name>@<frame>"``:
(n, 3) float64 world-space vertices in Blender's frame (Z-up, metres after the
importer's unit conversion), plus ``"__names__"`` (object names),
``"__frames__"`` and ``"__meta__"`` (a JSON string with Blender's version and
the import options used).  Blender's own evaluation (modifiers: mesh
sequence cache for point caches, armature for UsdSkel rigs) is used, so
this is what an artist opening the shot would see.
"""

from __future__ import annotations

import argparse
import json
import sys


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stage")
    parser.add_argument("--frames", required=True, help="comma-separated integer frames")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)

    import bpy
    import numpy as np

    bpy.ops.wm.read_factory_settings(use_empty=True)
    options = {"filepath": args.stage}
    result = bpy.ops.wm.usd_import(**options)
    if "FINISHED" not in result:
        print(f"{args.stage}: Blender USD import failed: {result}", file=sys.stderr)
        return 1
    scene = bpy.context.scene
    frames = [int(f) for f in args.frames.split(",") if f.strip()]
    meshes = sorted((o for o in scene.objects if o.type == "MESH"), key=lambda o: o.name)
    data = {}
    for frame in frames:
        scene.frame_set(frame)
        depsgraph = bpy.context.evaluated_depsgraph_get()
        for obj in meshes:
            evaluated = obj.evaluated_get(depsgraph)
            mesh = evaluated.to_mesh()
            co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
            mesh.vertices.foreach_get("co", co)
            m = np.array(evaluated.matrix_world, dtype=np.float64)
            co = co.reshape(-1, 3).astype(np.float64)
            data[f"{obj.name}@{frame}"] = co @ m[:3, :3].T + m[:3, 3]
            evaluated.to_mesh_clear()
    meta = {
        "blender": bpy.app.version_string,
        "options": options,
        "modifiers": {o.name: [mod.type for mod in o.modifiers] for o in meshes},
        "parents": {o.name: o.parent.name if o.parent else "" for o in meshes},
    }
    np.savez(
        args.out,
        __names__=np.array([o.name for o in meshes]),
        __frames__=np.array(frames),
        __meta__=np.array(json.dumps(meta)),
        **data,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
