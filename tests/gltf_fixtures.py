"""Small glTF characters written by the tests themselves (GLB or .gltf with a data URI).

:func:`chain_character` writes a three-joint chain under a scaled, rotated ``Armature`` node:
a skinned column of vertices (two influences each) whose mesh node carries a matrix that glTF's
skinning ignores, a rigid ``Hat`` parented to the head through a static ``HatSocket`` node, and two
clips: ``Bend`` (LINEAR spine rotation, STEP hips translation, CUBICSPLINE head rotation, a spine
scale half precision cannot hold) and ``Turn`` (the hips alone).
"""

from __future__ import annotations

import base64
import json
import struct
from pathlib import Path

import numpy as np


class _Buf:
    def __init__(self):
        self.data = bytearray()
        self.views, self.accessors = [], []

    def add(self, arr: np.ndarray, kind: str, ctype: int = 5126, normalized: bool = False) -> int:
        arr = np.ascontiguousarray(arr)
        while len(self.data) % 4:
            self.data.append(0)
        self.views.append({"buffer": 0, "byteOffset": len(self.data), "byteLength": arr.nbytes})
        self.data += arr.tobytes()
        acc = {"bufferView": len(self.views) - 1, "componentType": ctype, "count": int(arr.shape[0]), "type": kind}
        if normalized:
            acc["normalized"] = True
        if kind in ("VEC3", "SCALAR") and ctype == 5126:
            flat = arr.reshape(arr.shape[0], -1)
            acc["min"], acc["max"] = flat.min(0).tolist(), flat.max(0).tolist()
        self.accessors.append(acc)
        return len(self.accessors) - 1


def _quat(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    h = np.radians(deg) / 2
    return np.r_[axis * np.sin(h), np.cos(h)]


def _trs(t, q, s):
    x, y, z, w = q
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m = np.eye(4)
    m[:3, :3] = r * np.asarray(s)[None, :]
    m[:3, 3] = t
    return m


#: Rest TRS of the chain's nodes: Armature, Hips, Spine, Head, HatSocket.
REST = {
    "Armature": ([0.0, 0.0, 0.0], list(_quat([1, 0, 0], -90)), [0.5, 0.5, 0.5]),
    "Hips": ([0.0, 0.0, 2.0], [0, 0, 0, 1], [1, 1, 1]),
    "Spine": ([0.0, 0.0, 1.0], [0, 0, 0, 1], [1, 1, 1]),
    "Head": ([0.0, 0.0, 1.0], [0, 0, 0, 1], [1, 1, 1]),
    "HatSocket": ([0.0, 0.0, 0.5], list(_quat([0, 0, 1], 30)), [1, 1, 1]),
}


def chain_character(path, binary: bool = True, weights_u8: bool = False) -> Path:
    """Write the chain character to ``path`` (``.glb`` when ``binary``, else ``.gltf`` with a data URI)."""
    path = Path(path)
    buf = _Buf()
    # nodes: 0 Armature, 1 Hips, 2 Spine, 3 Head, 4 Body (skinned mesh), 5 HatSocket, 6 Hat (rigid mesh)
    names = ["Armature", "Hips", "Spine", "Head"]
    nodes = []
    for n in names:
        t, q, s = REST[n]
        nodes.append({"name": n, "translation": t, "rotation": q, "scale": s})
    nodes[0]["children"] = [1, 4]
    nodes[1]["children"] = [2]
    nodes[2]["children"] = [3]
    nodes[3]["children"] = [5]
    body_matrix = _trs([3.0, 0, 0], _quat([0, 1, 0], 45), [2, 2, 2])  # ignored by glTF's skinning
    nodes.append({"name": "Body", "mesh": 0, "skin": 0, "matrix": body_matrix.T.ravel().tolist()})
    t, q, s = REST["HatSocket"]
    nodes.append({"name": "HatSocket", "translation": t, "rotation": q, "scale": s, "children": [6]})
    nodes.append({"name": "Hat", "mesh": 1, "translation": [0.1, 0.0, 0.2]})

    # rest world of the joints (Armature · Hips · ...), for the inverse bind matrices
    w = {}
    w["Armature"] = _trs(*REST["Armature"])
    w["Hips"] = w["Armature"] @ _trs(*REST["Hips"])
    w["Spine"] = w["Hips"] @ _trs(*REST["Spine"])
    w["Head"] = w["Spine"] @ _trs(*REST["Head"])
    ibm = np.stack([np.linalg.inv(w[n]) for n in ("Hips", "Spine", "Head")])
    # the body: a column of rings from z = 1.5 to 4.5 in the bind (world) frame, expressed in world units
    ring = np.array([[np.cos(a), np.sin(a)] for a in np.linspace(0, 2 * np.pi, 6, endpoint=False)]) * 0.3
    zs = np.linspace(1.5, 4.5, 7)
    pts_w = np.array([[x, y, z] for z in zs for x, y in ring])  # bind pose in the armature's local frame
    pts = (np.c_[pts_w, np.ones(len(pts_w))] @ w["Armature"].T)[:, :3]  # world
    faces = []
    for r in range(len(zs) - 1):
        for k in range(6):
            a, b = r * 6 + k, r * 6 + (k + 1) % 6
            faces += [[a, b, a + 6], [b, b + 6, a + 6]]
    faces = np.array(faces, dtype=np.uint16)
    z = pts_w[:, 2]
    j = np.stack([np.where(z < 3.0, 0, 1), np.where(z < 3.0, 1, 2), np.zeros_like(z), np.zeros_like(z)], 1)
    u = np.clip(((z - 1.5) % 1.5) / 1.5, 0, 1)
    wts = np.stack([1 - u, u, np.zeros_like(u), np.zeros_like(u)], 1)
    if weights_u8:
        wq = np.round(wts * 255).astype(np.uint8)
        wq[:, 0] = 255 - wq[:, 1]
        w_acc = buf.add(wq, "VEC4", 5121, normalized=True)
    else:
        w_acc = buf.add(wts.astype(np.float32), "VEC4")
    body = {"attributes": {"POSITION": buf.add(pts.astype(np.float32), "VEC3"),
                           "JOINTS_0": buf.add(j.astype(np.uint8), "VEC4", 5121),
                           "WEIGHTS_0": w_acc},
            "indices": buf.add(faces.ravel(), "SCALAR", 5123)}
    hat_pts = np.array([[-0.2, 0, 0], [0.2, 0, 0], [0, 0.2, 0], [0, 0, 0.3]], dtype=np.float32)
    hat = {"attributes": {"POSITION": buf.add(hat_pts, "VEC3")},
           "indices": buf.add(np.array([0, 1, 2, 0, 1, 3, 1, 2, 3, 0, 2, 3], np.uint16), "SCALAR", 5123)}
    skin = {"joints": [1, 2, 3], "inverseBindMatrices": buf.add(ibm.transpose(0, 2, 1).astype(np.float32), "MAT4")}

    times = np.array([0.0, 0.5, 1.0, 1.5], dtype=np.float32)
    spine_rot = np.array([_quat([1, 0, 0], a) for a in (0, 40, 80, 20)], dtype=np.float32)
    hips_tr = np.array([[0, 0, 2], [0.3, 0, 2], [0.6, 0.1, 2], [0.2, 0, 2]], dtype=np.float32)
    head_cubic = np.stack([np.stack([np.zeros(4), _quat([0, 1, 0], a), np.zeros(4)]) for a in (0, 30, -20, 10)])
    head_cubic[:, 0] = head_cubic[:, 2] = 0.1 * np.array([0.2, -0.1, 0.3, 0.0])  # tangents
    spine_scale = np.array([[1, 1, 1], [0.99994, 1.00003, 0.99997], [1.00002, 0.99995, 1.0], [1, 1, 1]], dtype=np.float32)
    t_in = buf.add(times, "SCALAR")
    bend = {"name": "Bend",
            "samplers": [{"input": t_in, "output": buf.add(spine_rot, "VEC4")},
                         {"input": t_in, "output": buf.add(hips_tr, "VEC3"), "interpolation": "STEP"},
                         {"input": t_in, "output": buf.add(head_cubic.reshape(-1, 4).astype(np.float32), "VEC4"),
                          "interpolation": "CUBICSPLINE"},
                         {"input": t_in, "output": buf.add(spine_scale, "VEC3")}],
            "channels": [{"sampler": 0, "target": {"node": 2, "path": "rotation"}},
                         {"sampler": 1, "target": {"node": 1, "path": "translation"}},
                         {"sampler": 2, "target": {"node": 3, "path": "rotation"}},
                         {"sampler": 3, "target": {"node": 2, "path": "scale"}}]}
    t2 = buf.add(np.array([0.0, 1.0], np.float32), "SCALAR")
    turn = {"name": "Turn",
            "samplers": [{"input": t2, "output": buf.add(np.array([_quat([0, 0, 1], 0), _quat([0, 0, 1], 90)],
                                                                      np.float32), "VEC4")}],
            "channels": [{"sampler": 0, "target": {"node": 1, "path": "rotation"}}]}
    doc = {"asset": {"version": "2.0", "generator": "hmc-usd tests"}, "scene": 0,
           "scenes": [{"nodes": [0]}], "nodes": nodes,
           "meshes": [{"name": "Body", "primitives": [body]}, {"name": "Hat", "primitives": [hat]}],
           "skins": [skin], "animations": [bend, turn],
           "accessors": buf.accessors, "bufferViews": buf.views, "buffers": [{"byteLength": len(buf.data)}]}
    while len(buf.data) % 4:
        buf.data.append(0)
    doc["buffers"][0]["byteLength"] = len(buf.data)
    if binary:
        js = json.dumps(doc).encode()
        js += b" " * (-len(js) % 4)
        blob = bytes(buf.data)
        total = 12 + 8 + len(js) + 8 + len(blob)
        path.write_bytes(struct.pack("<4sII", b"glTF", 2, total) + struct.pack("<II", len(js), 0x4E4F534A) + js
                         + struct.pack("<II", len(blob), 0x004E4942) + blob)
    else:
        doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(bytes(buf.data)).decode()
        path.write_text(json.dumps(doc))
    return path
