"""Which path ``hmc`` takes for a (source, target) pair, and why: one table of thresholds, one record.

:class:`~hmc_usd.methods.hmc.HMCMethod` decides each pair in one place,
:meth:`HMCMethod.route <hmc_usd.methods.hmc.HMCMethod.route>`, in this order:

1. **copy** — the target is (nearly) the source's own surface (its unrigged copy, the same surface
   re-tessellated): the target vertices within :attr:`Thresholds.copy_distance` of the source
   surface, in unit-height space (their :attr:`Thresholds.copy_quantile`).  The target takes the
   source's own part rig, lifted through each vertex's closest source point, plus the source's
   detail interpolated over the same triangle: copying is exactly right there, and nothing
   learned can beat it.  Measured (BENCHMARKS.md ``## Humanoid check`` has the humanoid figures;
   ``benchmarks/copy_cases.py``): CesiumMan onto its surface slid / subdivided / decimated 0.033 /
   0.009 / 0.014 ×10⁻² against nn-transfer's 0.19 / 0.19 / 0.33 (the model's own path 1.49 /
   2.55 / 1.06); onto its own copy 0 against 0.18.
2. **nn-transfer** (``fallback``) — the source or the target is not humanoid
   (:func:`hmc_usd.methods.humanoid.humanoid_score`: the model's joint tree against the template,
   and the body's shape: two feet on the ground, the head above them).
3. **hmc** — the model, with the heads the pair takes (the builds head when either character is a
   build of pieces: several welded pieces, none with more than :attr:`Thresholds.build_largest_piece`
   of the vertices), each character's rest as the rest-alignment read it (as delivered, re-posed,
   or not trusted), and the joint refinement on both characters or on neither.

:class:`Route` is that decision, frozen; ``info["route"]`` is its :meth:`Route.as_info`.
Every threshold the decision uses is in :data:`THRESHOLDS`, except what comes with a fitted file: the model
config's rest dead zone and shortest bone (``HMCConfig.rest_dead_zone`` / ``rest_min_bone``), and the joint
refinement's range (``JointRefinement.fits`` / ``max_rest_degrees``, fitted with it).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field


@dataclass(frozen=True)
class Thresholds:
    """Every number ``hmc``'s route depends on (unit heights unless said otherwise)."""

    #: copy: the ``copy_quantile`` of the target vertices' distances to the source surface at most
    #: this (unit heights; each normalised to its own unit height).
    copy_distance: float = 0.005
    copy_quantile: float = 0.99
    #: copy: not measured when the two normalised bounding boxes differ by more than this on an axis.
    copy_extent: float = 0.016
    #: humanoid: the model's joint points within this RMS distance of the template (``humanoid.py``).
    #: With feet centring every one of 173 humanoids scores at most 0.134 (Quaternius Banana) and the
    #: closest non-humanoid that the shape check passes, Quaternius Bat, 0.149 (BENCHMARKS.md
    #: ``## Humanoid check``).
    humanoid_score: float = 0.14
    #: humanoid: the head (top slab's area centroid) at most this far, horizontally, from the feet's
    #: (bottom slab's): a quadruped's head is ahead of its legs.
    humanoid_stack: float = 0.23
    #: humanoid: at some height near the ground (``feet_heights``) the mesh's cross-section has two
    #: pieces at least ``feet_apart`` apart, the smaller of the two largest holding at least this
    #: share of the section's length (two feet; a cylinder, a stinger, a box has one).
    humanoid_feet: float = 0.2
    feet_heights: tuple = (0.02, 0.04, 0.06, 0.08, 0.10, 0.12)
    feet_gap: float = 0.02
    feet_apart: float = 0.05
    #: slabs of :func:`~hmc_usd.methods.humanoid.body_shape`: the bottom and the top of the height.
    bottom_slab: float = 0.25
    top_slab: float = 0.15
    #: build of pieces: several welded pieces, none with more than this share of the vertices.
    build_largest_piece: float = 0.5
    #: rest alignment: a rest this far (degrees) from the rest template on some part is re-posed ...
    repose_degrees: float = 20.0
    #: ... this many times, each from the skinning predicted on the last ...
    repose_steps: int = 2
    #: ... and kept only when the re-posed mesh is within this share of the first difference.
    repose_converged: float = 0.5
    #: builds: a limb is trusted to tell its rest only where its mirror limb's differs by at most this (°).
    mirror_degrees: float = 15.0
    #: mirror limbs: tree parts whose rest joints mirror across x = 0 within this (unit heights).
    mirror_tolerance: float = 0.03
    #: rest alignment leaves the torso alone: parts whose bone's cosine with +Y exceeds this (and the
    #: clavicles, sideways off them by the same cosine with ±X) ...
    torso_up: float = 0.7
    #: ... and, on builds, the legs: parts whose bone's cosine with −Y exceeds this.
    legs_down: float = 0.85
    #: detail: target vertices whose attenuation is at most this take none.
    detail_min_gain: float = 1e-6

    def as_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


#: The one table (see :class:`Thresholds`).
THRESHOLDS = Thresholds()

#: The paths a pair can take.
PATHS = ("copy", "nn-transfer", "hmc")


@dataclass(frozen=True)
class Route:
    """One pair's path through ``hmc`` and why (see the module docstring).

    ``path``: one of :data:`PATHS`; ``reason``: one line saying why; ``heads``: "default heads",
    "builds head" or "none (copy)" / "none (nn-transfer)"; ``source_rest`` / ``target_rest``: how
    each rest was read ("as delivered", "re-posed (…)", "not trusted"; "" when the model did not
    run); ``refinement``: the joint refinement's note ("refined", "off", "not used: …", "" when the
    model did not run); ``fallback``: "none" or "nn-transfer"; ``humanoid``: each character's
    humanoid check (score and shape) or None when not checked; ``humanoid_check``: why not, when
    not; ``copy_distance``: the target's distance to the source surface
    (:attr:`Thresholds.copy_quantile`), None when not measured.
    """

    path: str
    reason: str
    heads: str = ""
    source_rest: str = ""
    target_rest: str = ""
    refinement: str = ""
    fallback: str = "none"
    humanoid: dict | None = field(default=None, compare=False)
    humanoid_check: str = ""
    copy_distance: float | None = None

    def __post_init__(self):
        if self.path not in PATHS:
            raise ValueError(f"route path must be one of {PATHS}, got {self.path!r}")

    def as_info(self) -> dict:
        """The JSON-able record written as ``info["route"]``."""
        out = {"path": self.path, "reason": self.reason, "heads": self.heads, "sourceRest": self.source_rest,
               "targetRest": self.target_rest, "jointRefinement": self.refinement, "fallback": self.fallback}
        if self.copy_distance is not None:
            out["copyDistance"] = round(float(self.copy_distance), 6)
        if self.humanoid is not None:
            out["humanoid"] = self.humanoid
        if self.humanoid_check:
            out["humanoidCheck"] = self.humanoid_check
        return out

    def summary(self) -> str:
        """One line: the path, then what decided it."""
        bits = [self.path]
        if self.path == "hmc":
            bits += [self.heads, f"rests: {self.source_rest} / {self.target_rest}", f"refinement: {self.refinement}"]
        bits.append(self.reason)
        return "; ".join(b for b in bits if b)
