"""Rigid multi-piece characters (robots, armour, props) with one-bone ground-truth skinning.

:func:`rigid_pieces` cuts a character's surface into separate rigid pieces along its
parts: every face goes to its **dominant joint** (the largest sum of its three corners'
skin weights), faces of one (original piece, joint) form one piece with its own copies of
the vertices, so pieces share no vertices.  Then, per piece:

* ``close``: each boundary loop of the cut is capped by a fan around the loop's centroid,
  so the pieces are closed shells (loops through a non-manifold vertex are left open);
* ``boxes``: the probability that a piece is replaced by a box: the bounds of the piece in
  its joint's bind frame, midpoint-subdivided once (26 vertices, closed);
* ``gap``: every piece is scaled about its centroid by ``1 − gap / extent`` (≥ 0.8), so
  its ends recede by about ``gap / 2`` and neighbouring pieces no longer touch;
* ``props`` / ``plates``: rigid boxes on one bone each — a sword in the right hand, a
  shield on the left forearm; plates (chest, back, shoulder pads, thigh plates) a
  centimetre above the part's surface.

Ground truth: every vertex is skinned to its piece's joint alone (one-hot weights), so the
posed ground truth moves each piece rigidly; ``piece`` holds the piece id of every vertex
and ``piece_names`` ``"<joint>"``, ``"box:<joint>"``, ``"prop:<name>"``, ``"plate:<name>"``.
All units are metres (canonical frame, Y-up).
"""

from __future__ import annotations

import numpy as np

from .characters import Character

#: Props: (name, joint, kind).  Plates: (name, joint, outward direction in the body frame: +x left, +y up, +z front).
PROPS = (("sword", "RightHand"), ("shield", "LeftForeArm"))
PLATES = (("chest", "Spine1", (0.0, 0.0, 1.0)), ("back", "Spine1", (0.0, 0.0, -1.0)),
          ("shoulder_l", "LeftArm", (0.0, 1.0, 0.0)), ("shoulder_r", "RightArm", (0.0, 1.0, 0.0)),
          ("thigh_l", "LeftUpLeg", (0.0, 0.0, 1.0)), ("thigh_r", "RightUpLeg", (0.0, 0.0, 1.0)))


def box_mesh(lo, hi, subdivisions: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Closed axis-aligned box (outward triangles) from corner ``lo`` (3,) to ``hi`` (3,), midpoint-subdivided."""
    from .remesh import midpoint_subdivide

    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    c = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], np.float64)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.int64)
    v = lo + c * (hi - lo)
    for _ in range(subdivisions):
        v, f, _ = midpoint_subdivide(v, f)
    return v, f


def dominant_joint(weights, faces) -> np.ndarray:
    """(F,) int64: the joint with the largest summed skin weight over each face's corners."""
    return np.argmax(np.asarray(weights, np.float64)[np.asarray(faces)].sum(1), axis=1)


def cap_holes(vertices, faces) -> tuple[np.ndarray, np.ndarray, int]:
    """Cap every simple boundary loop of a consistently oriented mesh with a centroid fan.

    Returns (vertices (V + L, 3), faces (F + ΣL_i, 3), number of loops capped).  Loops that
    pass through a vertex with several outgoing boundary edges are left open.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = np.minimum(e[:, 0], e[:, 1]) * (len(v) + 1) + np.maximum(e[:, 0], e[:, 1])
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    boundary = e[counts[inv] == 1]
    if len(boundary) == 0:
        return v, f, 0
    out_deg = np.bincount(boundary[:, 0], minlength=len(v))
    nxt = {}
    for a, b in boundary:
        nxt[int(a)] = int(b)
    seen, new_v, new_f, n_loops = set(), [], [], 0
    for a0, _ in boundary:
        a0 = int(a0)
        if a0 in seen:
            continue
        loop, a, ok = [], a0, True
        while a not in seen:
            seen.add(a)
            loop.append(a)
            if out_deg[a] != 1 or a not in nxt:
                ok = False
                break
            a = nxt[a]
        if not ok or a != a0 or len(loop) < 3:
            continue
        c_idx = len(v) + len(new_v)
        new_v.append(v[loop].mean(0))
        for i in range(len(loop)):
            # the boundary edge runs a → b in its face; the cap runs b → a
            new_f.append([loop[(i + 1) % len(loop)], loop[i], c_idx])
        n_loops += 1
    if not new_v:
        return v, f, 0
    return np.concatenate([v, np.asarray(new_v)]), np.concatenate([f, np.asarray(new_f, np.int64)]), n_loops


def _body_frame(ch: Character) -> np.ndarray:
    """(3, 3) columns = the character's left, up, front directions in world coordinates."""
    from .rest_poses import body_axes

    left, fwd = body_axes(ch)
    return np.diag([left, 1.0, fwd])


def _plate(part: np.ndarray, out_dir: np.ndarray, thickness: float = 0.012, clearance: float = 0.01,
           cover: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """A thin box over the ``out_dir`` side of ``part`` (P, 3) vertices, covering ``cover`` of its extent."""
    n = out_dir / np.linalg.norm(out_dir)
    a = np.cross(n, [0.0, 1.0, 0.0] if abs(n[1]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    frame = np.stack([a, b, n], 1)  # columns
    loc = part @ frame
    lo, hi = loc.min(0), loc.max(0)
    mid, half = (lo + hi) / 2, (hi - lo) / 2 * cover
    box_lo = np.array([mid[0] - half[0], mid[1] - half[1], hi[2] + clearance])
    box_hi = np.array([mid[0] + half[0], mid[1] + half[1], hi[2] + clearance + thickness])
    v, f = box_mesh(box_lo, box_hi)
    return v @ frame.T, f


def _prop(ch: Character, name: str, joint: int, part: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    body = _body_frame(ch)
    head = ch.bind_world[joint, :3, 3]
    if name == "sword":
        # blade pointing forward from the hand, 0.8 m × 4 cm × 1.2 cm
        c = part.mean(0) if len(part) else head
        v, f = box_mesh([-0.02, -0.006, 0.0], [0.02, 0.006, 0.8])
        v = v @ body.T + c
        return v, f
    if name == "shield":
        left = body[:, 0]
        return _plate(part, left if "Left" in ch.joint_names[joint] else -left, thickness=0.015, clearance=0.02,
                      cover=1.6)
    raise ValueError(f"unknown prop {name!r}")


def rigid_pieces(ch: Character, rng: np.random.Generator | None = None, gap: float = 0.01, close: bool = True,
                 boxes: float = 0.0, props=(), plates=(), suffix: str = "rigid", hierarchy: bool = True) -> Character:
    """``ch`` as separate rigid pieces (see the module docstring).

    Parameters
    ----------
    ch : a canonical or rest-posed character (its bind is the pieces' rest)
    rng : for which pieces are boxed (needed when ``0 < boxes < 1``)
    gap : metres left between neighbouring pieces (0: they touch at the cuts)
    close : cap the cut boundaries; boxes : probability of replacing a piece by a box
    props : names from :data:`PROPS` (``"sword"``, ``"shield"``); plates : names from :data:`PLATES`
    """
    if gap < 0 or not 0.0 <= boxes <= 1.0:
        raise ValueError(f"gap must be ≥ 0 and boxes in [0, 1], got {gap}, {boxes}")
    if 0 < boxes < 1 and rng is None:
        raise ValueError("rigid_pieces: boxes in (0, 1) needs an rng")
    v0 = np.asarray(ch.vertices, np.float64)
    f0 = np.asarray(ch.faces, np.int64)
    names = list(ch.joint_names)
    fj = dominant_joint(ch.weights, f0)
    fp = np.asarray(ch.piece)[f0[:, 0]].astype(np.int64)
    keys = fp * len(names) + fj
    verts, faces, joints, labels = [], [], [], []
    n_boxed = n_capped = 0
    offset = 0
    for key in np.unique(keys):
        sel = f0[keys == key]
        ids, local = np.unique(sel, return_inverse=True)
        local = local.reshape(-1, 3)
        pv = v0[ids]
        j = int(key % len(names))
        label = names[j] if int(key // len(names)) == 0 else f"{ch.piece_names[int(key // len(names))]}:{names[j]}"
        if boxes >= 1 or (boxes > 0 and rng.random() < boxes):
            rot = ch.bind_world[j, :3, :3]
            loc = (pv - pv.mean(0)) @ rot
            bv, local = box_mesh(loc.min(0), loc.max(0))
            pv = bv @ rot.T + pv.mean(0)
            label = f"box:{label}"
            n_boxed += 1
        elif close:
            pv, local, n = cap_holes(pv, local)
            n_capped += n
        if gap > 0:
            ext = float(np.ptp(pv, axis=0).max())
            s = max(0.8, 1.0 - gap / max(ext, 1e-9))
            c = pv.mean(0)
            pv = c + (pv - c) * s
        verts.append(pv)
        faces.append(local + offset)
        joints.append(j)
        labels.append(label)
        offset += len(pv)
    body_mask = np.asarray(ch.piece) == 0
    dom_v = np.argmax(ch.weights, axis=1)
    frame = _body_frame(ch)
    extras = [(p, "prop") for p in props] + [(p, "plate") for p in plates]
    for p, kind in extras:
        if kind == "prop":
            spec = dict(PROPS)
            if p not in spec:
                raise ValueError(f"unknown prop {p!r}; known: {', '.join(spec)}")
            j = names.index(spec[p])
            part = v0[body_mask & (dom_v == j)]
            pv, pf = _prop(ch, p, j, part)
        else:
            spec = {n: (jn, d) for n, jn, d in PLATES}
            if p not in spec:
                raise ValueError(f"unknown plate {p!r}; known: {', '.join(spec)}")
            jn, direction = spec[p]
            j = names.index(jn)
            part = v0[body_mask & (dom_v == j)]
            if len(part) < 4:
                continue
            pv, pf = _plate(part, frame @ np.asarray(direction, np.float64))
        verts.append(pv)
        faces.append(pf + offset)
        joints.append(j)
        labels.append(f"{kind}:{p}")
        offset += len(pv)
    sizes = [len(v) for v in verts]
    piece = np.repeat(np.arange(len(verts)), sizes)
    joint_of_vertex = np.repeat(np.asarray(joints), sizes)
    w = np.zeros((offset, len(names)))
    w[np.arange(offset), joint_of_vertex] = 1.0
    from .derive import derived

    meta = {"rigid": {"gap": gap, "close": close, "boxes": boxes, "boxed": n_boxed, "capped_loops": n_capped,
                      "props": list(props), "plates": list(plates), "pieces": len(verts)}}
    return derived(ch, suffix, np.concatenate(verts), np.concatenate(faces), w, piece, labels, meta=meta,
                   hierarchy=hierarchy)


def random_rigid(ch: Character, rng: np.random.Generator, suffix: str = "rigid", hierarchy: bool = True) -> Character:
    """A random rigid construction: gaps 0.3–1.5 cm, closed, boxed with p ∈ {0, 0.3, 1}, 0–2 props, 0–4 plates."""
    boxes = float(rng.choice([0.0, 0.3, 1.0], p=[0.5, 0.3, 0.2]))
    props = [p for p, _ in PROPS if rng.random() < 0.35]
    plates = [p[0] for p in PLATES if rng.random() < 0.35]
    return rigid_pieces(ch, rng, gap=float(rng.uniform(0.003, 0.015)), close=True, boxes=boxes, props=props,
                        plates=plates, suffix=suffix, hierarchy=hierarchy)
