"""Plain numpy data passed between the stages of the flow ``usd → geometry → model → usd``.

Nothing here imports pxr or torch.  All positions are in the *canonical
frame*: world space of the stage, converted to Y-up and metres
(``metersPerUnit`` and ``upAxis`` already applied by the reader).  Methods
normalise to unit height themselves (:mod:`hmc_usd.geometry.normalize`).

Transforms are 4×4 float64 in the column-vector convention,
``p' = M[:3, :3] @ p + M[:3, 3]`` (USD's Gf matrices are row-vector: the
USD layer converts at its boundary).

Dimension names: V vertices, F triangles, T frames (time samples),
J skeleton joints, P parts (the model's handles), K influences kept per
vertex when writing.

**One skinned character, two views.**  :class:`SkinnedCharacter` is the rig: a
bind-pose mesh, its joints and their skinning weights (what the UsdSkel reader
:func:`hmc_usd.usd.read_skel.read_skinned` returns, what the training data builds
from Anny bodies, stylizes and reduces, what the evaluation's ground truth poses).
:class:`SourceAnimation` is the same kind of character seen as *animation*, what
the retargeting methods consume: every mesh of the source merged (unskinned ones
too), blend shapes applied, per-frame points.  Its :class:`Skeleton` is the joint
part of the rig (the fields of :class:`SkinnedCharacter` a source's joints need,
no weights: no method reads them), read by the same UsdSkel code; a point-cache
source has none.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class MeshRange:
    """Where one USD Mesh prim lives inside a merged character.

    Attributes
    ----------
    prim_path : str
        Path of the Mesh prim on the composed stage.
    start, count : int
        The mesh's vertices are ``vertices[start:start + count]`` of the merged mesh.
    face_start, face_count : int
        Its triangles are ``faces[face_start:face_start + face_count]``.
    local_to_canonical : (4, 4) float64
        Maps the mesh's authored (local) points to the canonical frame at the
        rest time; the writer applies its inverse to put results back.
    skel_bound : bool
        Target meshes only: the input skins this mesh with UsdSkel (joint
        influences or blend shapes).  Its rest vertices are then the bind pose
        and ``local_to_canonical`` is the mesh's own transform, the one that
        holds once the writer switches that skinning off.
    """

    prim_path: str
    start: int
    count: int
    face_start: int = 0
    face_count: int = 0
    local_to_canonical: np.ndarray = field(default_factory=lambda: np.eye(4))
    skel_bound: bool = False


@dataclass(frozen=True, eq=False)
class SkinnedCharacter:
    """A skinned character: bind-pose mesh, joints and skinning weights (canonical frame, metres).

    The one type for a rig, whatever made it: UsdSkel (:func:`hmc_usd.usd.read_skel.read_skinned`,
    animated, with ``prim_path``, ``meshes``, ``times``, ``world`` and ``frames``), an Anny body
    (:func:`hmc_usd.data.anny_chars.make_bodies`, with ``bone_tails`` and the phenotype in ``meta``)
    or a stylized one (:func:`hmc_usd.data.stylize.stylize`, with accessory pieces).  The arrays
    are held as given (no copy, no dtype change): the data builders move vertices and joints in
    place (:func:`hmc_usd.data.stylize.ground`).

    Attributes
    ----------
    rest_vertices : (V, 3) float64
        Bind-pose vertices.
    faces : (F, 3) int64
        Triangles, right-handed (outward normals).
    weights : (V, J) float64, dense ndarray or scipy.sparse CSR
        Joint influences, rows sum to 1, columns in ``joint_names`` order.  The UsdSkel reader
        gives CSR (a real rig has a few influences per vertex: CSR holds exactly what is
        authored, and the evaluation's figures are computed from it); the synthetic rigs are
        dense (stylization blends and indexes columns).
        :func:`hmc_usd.geometry.skinning.lbs` takes either.
    joint_names : list[str]
        J joint names, parents before children: full UsdSkel paths (``"Hips/Spine"``) when
        read from a stage, bone labels (``"Spine"``) for Anny bodies.
    parents : (J,) int64
        Parent index per joint, -1 for roots.
    bind_world : (J, 4, 4) float64
        Joint bind transforms (world, column-vector).
    bone_tails : (J, 3) float64 or None
        Rest bone tail points (Anny and stylized rigs).
    piece_names : list[str]
        The mesh pieces: ``"body"``, then one per accessory added.
    piece_of_vertex : (V,) int64
        Index into ``piece_names`` per vertex (zeros when not given).
    meta : dict
        Provenance, e.g. ``{"phenotype": {...}}`` of an Anny body.
    prim_path : str
        The SkelRoot it was read from ("" when not read from a stage).
    meshes : list[MeshRange]
        Mesh prims in merge order (``start``/``count``, ``face_start``/``face_count``,
        ``local_to_canonical``: geomBindTransform, Skeleton to world, canonical).
    times : (T,) float64 or None
        USD time codes of ``world`` and ``frames``.
    world : (T, J, 4, 4) float64 or None
        Animated joint world transforms at ``times``.
    frames : (T, V, 3) float64 or None
        UsdSkel's own skinned points at ``times`` (the reference the evaluation compares with).
    """

    rest_vertices: np.ndarray
    faces: np.ndarray
    weights: object
    joint_names: list
    parents: np.ndarray
    bind_world: np.ndarray
    bone_tails: np.ndarray | None = None
    piece_names: list = field(default_factory=lambda: ["body"])
    piece_of_vertex: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    prim_path: str = ""
    meshes: list = field(default_factory=list)
    times: np.ndarray | None = None
    world: np.ndarray | None = None
    frames: np.ndarray | None = None

    def __post_init__(self):
        v_count, j_count = len(self.rest_vertices), len(self.joint_names)
        if np.shape(self.rest_vertices) != (v_count, 3):
            raise ValueError(f"rest_vertices must be (V, 3), got {np.shape(self.rest_vertices)}")
        if np.shape(self.faces)[1:] != (3,):
            raise ValueError(f"faces must be (F, 3), got {np.shape(self.faces)}")
        if tuple(self.weights.shape) != (v_count, j_count):
            raise ValueError(f"weights must be (V, J) = ({v_count}, {j_count}), got {tuple(self.weights.shape)}")
        if np.shape(self.parents) != (j_count,) or np.shape(self.bind_world) != (j_count, 4, 4):
            raise ValueError(f"parents must be (J,) and bind_world (J, 4, 4) with J = {j_count}, got "
                             f"{np.shape(self.parents)} and {np.shape(self.bind_world)}")
        if self.piece_of_vertex is None:
            object.__setattr__(self, "piece_of_vertex", np.zeros(v_count, np.int64))

    def height(self) -> float:
        """Y extent of the bind-pose mesh (metres)."""
        return float(np.ptp(self.rest_vertices[:, 1]))

    def index(self, name: str) -> int:
        """Index of joint ``name`` in ``joint_names``."""
        return self.joint_names.index(name)

    def rest_local(self) -> np.ndarray:
        """(J, 4, 4) float64: bind transforms relative to the parent joint (UsdSkel ``restTransforms``)."""
        out = self.bind_world.copy()
        for j, p in enumerate(self.parents):
            if p >= 0:
                out[j] = np.linalg.inv(self.bind_world[p]) @ self.bind_world[j]
        return out


@dataclass(frozen=True)
class Skeleton:
    """The joints of a skinned source (:attr:`SourceAnimation.skeleton`): the joint fields of
    :class:`SkinnedCharacter`, read by the same UsdSkel code (:mod:`hmc_usd.usd.read_skel`).

    Attributes
    ----------
    joint_names : list[str]
        Full joint paths as authored (``"Hips/Spine"``), length J.
    parents : (J,) int64
        Parent index per joint, -1 for roots.
    bind_world : (J, 4, 4) float64
        Joint bind transforms in the canonical frame.
    world : (T, J, 4, 4) float64 or None
        Animated joint transforms in the canonical frame per frame.
    """

    joint_names: list
    parents: np.ndarray
    bind_world: np.ndarray
    world: np.ndarray | None = None


@dataclass(frozen=True)
class SourceAnimation:
    """A skinned or point-cached source character read from a stage, as animation.

    The view the retargeting methods consume (module docstring): every mesh merged, blend
    shapes applied, posed points per frame; a skinned source's rig is a
    :class:`SkinnedCharacter` (:func:`hmc_usd.usd.read_skel.read_skinned`).

    Attributes
    ----------
    prim_path : str
        The SkelRoot (or point-cache Mesh / Xform) it was read from.
    rest_vertices : (V, 3) float64
        Bind-pose (rest) vertices, canonical frame, metres.
    faces : (F, 3) int64
        Triangles (n-gons fan-triangulated, winding made right-handed).
    times : (T,) float64
        USD time codes of the frames.
    frames : (T, V, 3) float64
        Posed vertices per frame, canonical frame, metres.
    meshes : list[MeshRange]
        Per-mesh vertex/face ranges inside the merged character.
    skeleton : Skeleton or None
    time_codes_per_second : float
    rest : str
        Where ``rest_vertices`` came from: ``"bind pose"`` (skinned), ``"authored default
        points"`` or ``"first frame (time code t)"`` (point caches; see
        :func:`hmc_usd.usd.read_source.point_cache_rest`).
    """

    prim_path: str
    rest_vertices: np.ndarray
    faces: np.ndarray
    times: np.ndarray
    frames: np.ndarray
    meshes: list
    skeleton: Skeleton | None = None
    time_codes_per_second: float = 24.0
    rest: str = "bind pose"


@dataclass(frozen=True)
class AuthoredAttribute:
    """An attribute the input authors on a prim (a value or time samples), as the writer blocks it.

    Attributes
    ----------
    name : str
        Property name (``"normals"``, ``"primvars:skel:jointIndices"``).
    type_name : str
        Its Sdf value type name as authored (``"normal3f[]"``, ``"int[]"``).
    uniform : bool
        Declared ``uniform`` (else varying).
    """

    name: str
    type_name: str
    uniform: bool = False


@dataclass(frozen=True)
class MeshWriteContext:
    """What the input authors on one target Mesh that the written layers must switch off.

    Attributes
    ----------
    stale_normals : tuple[AuthoredAttribute, ...]
        Authored ``normals`` / ``primvars:normals``: they would not match the new points,
        so both layers block them.
    skinning_attributes, skinning_relationships : tuple[AuthoredAttribute, ...], tuple[str, ...]
        The input's UsdSkel skinning the *points* layer clears (``skel_bound`` meshes only;
        ``skel:skeleton`` is always among the relationships then, to stop an inherited one).
    rig_stale_attributes, rig_stale_relationships : tuple[AuthoredAttribute, ...], tuple[str, ...]
        What the *rig* layer still clears after authoring its own binding (blend shapes,
        dual-quaternion blend weights).
    """

    stale_normals: tuple = ()
    skinning_attributes: tuple = ()
    skinning_relationships: tuple = ()
    rig_stale_attributes: tuple = ()
    rig_stale_relationships: tuple = ()


@dataclass(frozen=True)
class WriteContext:
    """What the USD writer needs from the input stage, captured by the reader at the rest time.

    The writer then never queries the live stage about the target (the stage could
    have changed, and the reader's rest time is the one the rest vertices were read at).

    Attributes
    ----------
    rest_time : float or None
        The time code it was read at (:func:`hmc_usd.usd.stage.rest_time`; None: the
        default time).
    canonical_to_root : (4, 4) float64
        Canonical frame → the target prim's local space at the rest time, column-vector:
        the rig layer's skeleton space (``K`` in :mod:`hmc_usd.usd.rig_layer`).  None when
        that transform is singular.
    can_hold_rig : bool
        Whether the target prim can become a SkelRoot (it is neither a Mesh nor the
        pseudo-root).
    meshes : tuple[MeshWriteContext, ...]
        One per ``TargetCharacter.meshes``, in that order.
    """

    rest_time: float | None
    canonical_to_root: np.ndarray | None
    can_hold_rig: bool
    meshes: tuple = ()


@dataclass(frozen=True)
class TargetCharacter:
    """The unrigged target: every Mesh under the target prim merged.

    Attributes
    ----------
    prim_path : str
        The ``--target`` prim.
    rest_vertices : (V, 3) float64
        Rest vertices, canonical frame, metres.
    faces : (F, 3) int64
        Triangles (fan-triangulated, right-handed).
    meshes : list[MeshRange]
        Per-mesh ranges and local→canonical transforms for writing back.
    instance_roots : list[str]
        Instanceable prims above target meshes (the writer un-instances them).
    write_context : WriteContext or None
        What the writer needs from the input stage, captured by
        :func:`hmc_usd.usd.read_target.read_target`; None for a hand-made target (the
        writer then captures it itself, with the same function, at the rest time).
    """

    prim_path: str
    rest_vertices: np.ndarray
    faces: np.ndarray
    meshes: list
    instance_roots: list = field(default_factory=list)
    write_context: WriteContext | None = None


class MethodOutput:
    """What every retargeting method returns (canonical frame, metres).

    A method whose output is exactly an LBS rig may leave ``points`` out
    (``points=None``) and give ``rest_vertices`` instead: the points are then
    ``lbs(rest_vertices, part_weights, part_transforms)``, computed a chunk
    of frames at a time by :meth:`frame_points` (what the USD writer does, so
    a long shot on a dense target never holds all T × V × 3 values at once).

    Attributes
    ----------
    points : (T, V, 3) float64
        Target vertices per frame.  For methods with a rig this equals
        ``lbs(target_rest, part_weights, part_transforms)`` up to float error.
        For a streamed output (see :attr:`streamed`) reading this attribute
        **materialises** the whole array (8·T·V·3 bytes) and keeps it.
    part_weights : (V, P) float32
        Per-vertex part skinning, rows sum to 1.
    part_transforms : (T, P, 4, 4) float64
        Rest → posed rigid transform of each part per frame.
    info : dict
        Free-form method details recorded as provenance (checksum, config).
        ``info["timings"]`` (seconds per step, e.g. ``setup``, ``frames``), when
        present, is reported by the pipeline and not recorded as provenance.
    rest_vertices : (V, 3) float64 or None
        Full-resolution target rest vertices the rig skins; required when
        ``points`` is None.
    detail : callable or None
        With a streamed output: ``detail(start, stop)`` → (stop − start, V, 3)
        float64 offsets added to the rig's points of those frames (per-vertex
        motion no LBS rig can hold, e.g. :class:`hmc_usd.geometry.detail.DetailTransfer`).
        The points are then the rig plus this; the rig alone is ``part_weights`` /
        ``part_transforms``.
    """

    __slots__ = ("_points", "part_weights", "part_transforms", "info", "rest_vertices", "_skinning", "detail")

    def __init__(self, points=None, part_weights=None, part_transforms=None, info=None, *, rest_vertices=None,
                 detail=None):
        if part_weights is None or part_transforms is None:
            raise ValueError("MethodOutput needs part_weights and part_transforms")
        if points is None and rest_vertices is None:
            raise ValueError("MethodOutput needs points, or rest_vertices to skin them from the rig")
        self._points = points
        self.part_weights = part_weights
        self.part_transforms = part_transforms
        self.info = {} if info is None else info
        self.rest_vertices = None if rest_vertices is None else np.asarray(rest_vertices, dtype=np.float64)
        self._skinning = None
        if detail is not None and points is not None:
            raise ValueError("MethodOutput: detail offsets apply to a streamed output (points=None)")
        self.detail = detail

    def __repr__(self) -> str:
        return (f"MethodOutput(frames={self.frame_count}, vertices={self.vertex_count}, "
                f"parts={np.shape(self.part_weights)[-1]}, streamed={self.streamed})")

    @property
    def streamed(self) -> bool:
        """True while the points are not held in memory (computed from the rig on demand)."""
        return self._points is None

    @property
    def frame_count(self) -> int:
        return int(len(self._points) if self._points is not None else len(self.part_transforms))

    @property
    def vertex_count(self) -> int:
        return int(np.shape(self._points)[1] if self._points is not None else len(self.rest_vertices))

    @property
    def points(self) -> np.ndarray:
        if self._points is None:
            self._points = self.frame_points(0, self.frame_count)
        return self._points

    def _skinner(self):
        """The rig's :class:`~hmc_usd.geometry.skinning.Skinning` (built once, reused for every chunk)."""
        if self._skinning is None:
            from .geometry.skinning import Skinning

            # A sparse part_weights is accepted too (the writer skins its top-k weights this way).
            self._skinning = Skinning(self.rest_vertices, self.part_weights)
        return self._skinning

    def frame_points(self, start: int, stop: int) -> np.ndarray:
        """Points of frames ``start:stop``: (stop − start, V, 3) float64, canonical frame.

        A slice of ``points`` when they are held, else the LBS of the rig for
        just those frames (the full array is never built), plus ``detail`` when
        given; the LBS equals :func:`hmc_usd.geometry.skinning.lbs` up to float
        rounding (~1e-15 relative).
        """
        if self._points is not None:
            return np.asarray(self._points[start:stop], dtype=np.float64)
        pts = self._skinner()(self.part_transforms[start:stop])
        if self.detail is not None:
            pts += self.detail(start, stop)
        return pts
