"""The character cache: Anny humans and stylized characters at working resolution, one small npz each.

A character is identified by ``"{kind}_{seed:04d}"`` with kind ``human`` or
``stylized``; everything about it follows from (kind, seed) and the build
parameters, so the cache can always be rebuilt bit-for-bit on the same
software (anny 0.6.2, fast-simplification).

Per character (:func:`build_character`):

1. phenotype from ``numpy.random.default_rng([seed, KIND_CODE[kind]])``
   (:func:`hmc_usd.data.anny_chars.sample_phenotypes`, 20 % children);
2. stylized only: :func:`hmc_usd.data.stylize.stylize` with
   :func:`~hmc_usd.data.stylize.sample_style` from the same generator;
3. working mesh (:func:`hmc_usd.geometry.coarsen.working_mesh`, per-piece QEM,
   ``target_vertices`` ≈ 2500); skin weights carried to it by the barycentric
   map of each working vertex onto the full surface, rows renormalised to 1;
4. the model's static structures on the working mesh, built once:
   ``build_hierarchy(levels=1, ratio=0.6)`` → level-1 mesh, ``A[0]``,
   ``A_inv[0]`` and the graphs of both levels.

Files: ``<cache>/characters/v{FORMAT}_{target_vertices}/{name}.npz``.  Arrays
are stored in world metres (canonical frame, soles at y = 0); the loader
normalises with :class:`hmc_usd.geometry.normalize.Normalization` of the rest
vertices.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp

FORMAT = 1
KINDS = ("human", "stylized")
KIND_CODE = {"human": 1, "stylized": 2}
DEFAULT_TARGET_VERTICES = 2500
CHILD_FRACTION = 0.2
#: Accessories are kept at up to this many working vertices each.
ACCESSORY_VERTICES = 200


def default_cache_dir() -> Path:
    """``$HMC_DATA_DIR`` or ``<repo>/.cache/hmc_data`` (gitignored)."""
    env = os.environ.get("HMC_DATA_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / ".cache" / "hmc_data"


def character_dir(cache_dir=None, target_vertices: int = DEFAULT_TARGET_VERTICES) -> Path:
    return Path(cache_dir or default_cache_dir()) / "characters" / f"v{FORMAT}_{int(target_vertices)}"


def character_name(kind: str, seed: int) -> str:
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    return f"{kind}_{int(seed):04d}"


def parse_name(name: str) -> tuple[str, int]:
    """``"human_0003"`` → ("human", 3); a derived character's ``"+variant"`` suffix is ignored."""
    kind, seed = name.split("+", 1)[0].rsplit("_", 1)
    return kind, int(seed)


@dataclass(eq=False)
class Character:
    """One cached character at working resolution (world metres, canonical frame).

    A training record, not a second rig type: :func:`reduce_rig` builds it from a full-resolution
    :class:`~hmc_usd.structures.SkinnedCharacter` (the rig reduced to the working mesh, in the
    dtypes the npz stores) and adds the model's coarse level and graphs.

    Attributes
    ----------
    name : str
    vertices : (V, 3) float32, rest (bind) vertices
    faces : (F, 3) int32
    weights : (V, J) float32, skin weights, rows sum to 1
    joint_names : list[str] (J), parents : (J,) int64, bind_world : (J, 4, 4) float64 (rigid)
    piece : (V,) int16, which piece each vertex came from (0 = body, i = accessory i)
    piece_names : list[str]
    coarse_vertices : (V1, 3) float32, coarse_faces : (F1, 3) int32 (hierarchy level 1)
    graphs : [ (V, V), (V1, V1) ] scipy CSR (mesh_graph: 1-ring + ε edges, mean-normalised)
    A : [ (V1, V) CSR ], A_inv : [ (V, V1) CSR ]
    meta : dict (phenotype, style, build parameters)
    rest_delta : (J, 3, 3) float64 or None; set on a character *delivered* in another rest pose
        (:mod:`hmc_usd.data.rest_poses`): each joint's world-rotation change from the canonical
        (Anny A-pose) bind to this character's ``bind_world``.  A pose ``delta`` on the canonical
        rig drives it as ``delta @ rest_deltaᵀ`` (:func:`hmc_usd.data.rest_poses.own_delta`).
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    weights: np.ndarray
    joint_names: list
    parents: np.ndarray
    bind_world: np.ndarray
    piece: np.ndarray
    piece_names: list
    coarse_vertices: np.ndarray
    coarse_faces: np.ndarray
    graphs: list
    A: list
    A_inv: list
    meta: dict = field(default_factory=dict)
    rest_delta: np.ndarray | None = None

    @property
    def kind(self) -> str:
        return parse_name(self.name)[0]

    @property
    def seed(self) -> int:
        return parse_name(self.name)[1]

    @property
    def height(self) -> float:
        return float(np.ptp(self.vertices[:, 1]))

    @property
    def n_pieces(self) -> int:
        return len(self.piece_names)


def _put_csr(d: dict, key: str, m) -> None:
    m = sp.csr_matrix(m)
    d[f"{key}__data"] = m.data.astype(np.float32)
    d[f"{key}__indices"] = m.indices.astype(np.int32)
    d[f"{key}__indptr"] = m.indptr.astype(np.int32)
    d[f"{key}__shape"] = np.asarray(m.shape, np.int64)


def _get_csr(z, key: str) -> sp.csr_matrix:
    return sp.csr_matrix(
        (z[f"{key}__data"].astype(np.float64), z[f"{key}__indices"], z[f"{key}__indptr"]),
        shape=tuple(z[f"{key}__shape"]),
    )


def write_npz(path, arrays: dict) -> None:
    """``np.savez_compressed`` of ``arrays`` to ``path``, atomically (:func:`hmc_usd.atomic_io.write_atomically`)."""
    from ..atomic_io import write_atomically

    def save(tmp):
        with open(tmp, "wb") as fh:  # a file object: numpy adds no ".npz" to the temporary's name
            np.savez_compressed(fh, **arrays)

    write_atomically(path, save)


def save_character(ch: Character, path) -> None:
    """Write ``ch`` as a compressed npz (atomic rename)."""
    d = dict(
        vertices=ch.vertices.astype(np.float32),
        faces=ch.faces.astype(np.int32),
        weights=ch.weights.astype(np.float32),
        joint_names=np.asarray(ch.joint_names),
        parents=ch.parents.astype(np.int64),
        bind_world=ch.bind_world.astype(np.float64),
        piece=ch.piece.astype(np.int16),
        piece_names=np.asarray(ch.piece_names),
        coarse_vertices=ch.coarse_vertices.astype(np.float32),
        coarse_faces=ch.coarse_faces.astype(np.int32),
        meta=np.asarray(json.dumps(ch.meta, sort_keys=True)),
    )
    if ch.rest_delta is not None:
        d["rest_delta"] = np.asarray(ch.rest_delta, np.float64)
    for k, g in enumerate(ch.graphs):
        _put_csr(d, f"graph{k}", g)
    for k, (a, b) in enumerate(zip(ch.A, ch.A_inv)):
        _put_csr(d, f"A{k}", a)
        _put_csr(d, f"A_inv{k}", b)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_npz(path, d)


def load_character(path) -> Character:
    """Read a character npz written by :func:`save_character`."""
    path = Path(path)
    with np.load(path, allow_pickle=False) as z:
        levels = sum(1 for k in z.files if k.startswith("graph") and k.endswith("__shape"))
        return Character(
            name=path.stem,
            vertices=z["vertices"],
            faces=z["faces"],
            weights=z["weights"],
            joint_names=[str(s) for s in z["joint_names"]],
            parents=z["parents"],
            bind_world=z["bind_world"],
            piece=z["piece"],
            piece_names=[str(s) for s in z["piece_names"]],
            coarse_vertices=z["coarse_vertices"],
            coarse_faces=z["coarse_faces"],
            graphs=[_get_csr(z, f"graph{k}") for k in range(levels)],
            A=[_get_csr(z, f"A{k}") for k in range(levels - 1)],
            A_inv=[_get_csr(z, f"A_inv{k}") for k in range(levels - 1)],
            meta=json.loads(str(z["meta"])),
            rest_delta=z["rest_delta"] if "rest_delta" in z.files else None,
        )


def phenotype_for(kind: str, seed: int) -> dict:
    """The phenotype of character (kind, seed) (deterministic)."""
    from .anny_chars import sample_phenotypes

    rng = np.random.default_rng([int(seed), KIND_CODE[kind]])
    return sample_phenotypes(rng, 1, child_fraction=CHILD_FRACTION)[0]


def style_for(seed: int):
    """The stylization of ``stylized_{seed}`` (deterministic)."""
    from .stylize import sample_style

    rng = np.random.default_rng([int(seed), KIND_CODE["stylized"], 7])
    return sample_style(rng)


def full_rig(kind: str, seed: int, body=None):
    """The full-resolution rig (:class:`~hmc_usd.structures.SkinnedCharacter`) of a character
    (builds the Anny body if not given)."""
    from .anny_chars import make_bodies
    from .stylize import rounded, stylize

    if body is None:
        body = make_bodies([phenotype_for(kind, seed)])[0]
    rig = rounded(body)
    if kind == "stylized":
        rig = stylize(rig, style_for(seed))
    return rig


def reduce_rig(rig, name: str, target_vertices: int = DEFAULT_TARGET_VERTICES, meta: dict | None = None,
               densify: bool = False) -> Character:
    """Working-resolution :class:`Character` of a full-resolution rig, a
    :class:`~hmc_usd.structures.SkinnedCharacter` with dense weights (+ hierarchy, graphs).

    ``densify`` subdivides low-poly pieces as :func:`~hmc_usd.geometry.coarsen.working_mesh`
    does at inference (``--method hmc``'s default), so a user's low-poly character is
    trained on the mesh the model will see.  The Anny meshes are never low-poly.
    """
    from hmc_usd.geometry.coarsen import build_hierarchy, map_to_surface, working_mesh
    from hmc_usd.geometry.mesh import TriMesh

    # Each piece (body, accessories) is reduced on its own so that accessories keep
    # a usable resolution (≤ ACCESSORY_VERTICES each) and the body takes the rest.
    piece_ids = np.asarray(rig.piece_of_vertex)
    n_pieces = len(rig.piece_names)
    sizes = np.bincount(piece_ids, minlength=n_pieces)
    acc_budget = sum(min(int(n), ACCESSORY_VERTICES) for n in sizes[1:])
    budgets = [max(target_vertices - acc_budget, 200)] + [min(int(n), ACCESSORY_VERTICES) for n in sizes[1:]]
    verts, faces, weights, piece = [], [], [], []
    offset = 0
    for p in range(n_pieces):
        sel = np.flatnonzero(piece_ids == p)
        remap = np.full(len(piece_ids), -1, np.int64)
        remap[sel] = np.arange(len(sel))
        fmask = np.all(remap[rig.faces] >= 0, axis=1)
        # Rounded to 1 µm: BLAS / anny results differ by ulps with threads and batch
        # sizes, and QEM would amplify that into different working meshes.
        full = TriMesh(np.round(rig.rest_vertices[sel], 6), remap[rig.faces[fmask]])
        work = working_mesh(full, budgets[p], densify=densify).mesh
        # Each working vertex as barycentric coordinates on its nearest full face → weights.
        bary, _ = map_to_surface(work.vertices, full)
        w = np.asarray(bary @ rig.weights[sel])
        verts.append(work.vertices)
        faces.append(work.faces + offset)
        weights.append(w)
        piece.append(np.full(work.n_vertices, p, np.int16))
        offset += work.n_vertices
    work = TriMesh(np.concatenate(verts), np.concatenate(faces))
    w = np.concatenate(weights)
    w = np.where(w < 1e-4, 0.0, w)  # drop numerical dust, keep rows sparse-ish
    w /= w.sum(1, keepdims=True)
    piece = np.concatenate(piece)
    hier = build_hierarchy(work, levels=1, ratio=0.6)
    m = dict(meta or {})
    m.update(target_vertices=int(target_vertices), format=FORMAT, full_vertices=int(len(rig.rest_vertices)))
    return Character(
        name=name,
        vertices=work.vertices.astype(np.float32),
        faces=work.faces.astype(np.int32),
        weights=w.astype(np.float32),
        joint_names=list(rig.joint_names),
        parents=np.asarray(rig.parents, np.int64),
        bind_world=np.asarray(rig.bind_world, np.float64),
        piece=piece.astype(np.int16),
        piece_names=list(rig.piece_names),
        coarse_vertices=hier.meshes[1].vertices.astype(np.float32),
        coarse_faces=hier.meshes[1].faces.astype(np.int32),
        graphs=list(hier.graphs),
        A=list(hier.A),
        A_inv=list(hier.A_inv),
        meta=m,
    )


def build_character(kind: str, seed: int, target_vertices: int = DEFAULT_TARGET_VERTICES, body=None) -> Character:
    """Build one character (see module docstring); ``body`` skips the Anny forward pass."""
    rig = full_rig(kind, seed, body)
    meta = {"kind": kind, "seed": int(seed), "phenotype": phenotype_for(kind, seed)}
    if kind == "stylized":
        meta["style"] = style_for(seed).to_dict()
    return reduce_rig(rig, character_name(kind, seed), target_vertices, meta)


def build_cache(names, cache_dir=None, target_vertices: int = DEFAULT_TARGET_VERTICES, progress=None,
                batch: int = 32) -> list:
    """Build (only the missing) characters ``names`` into the cache; returns their paths.

    Anny bodies are made in batches of ``batch`` (one forward pass each).
    ``progress`` : optional callable ``(done, total, name)``.
    """
    from .anny_chars import make_bodies

    out_dir = character_dir(cache_dir, target_vertices)
    paths = [out_dir / f"{n}.npz" for n in names]
    todo = [(n, p) for n, p in zip(names, paths) if not p.is_file()]
    done = len(names) - len(todo)
    for b0 in range(0, len(todo), batch):
        chunk = todo[b0: b0 + batch]
        specs = [parse_name(n) for n, _ in chunk]
        bodies = make_bodies([phenotype_for(k, s) for k, s in specs])
        for (name, path), (kind, seed), body in zip(chunk, specs, bodies):
            save_character(build_character(kind, seed, target_vertices, body), path)
            done += 1
            if progress:
                progress(done, len(names), name)
    return paths
