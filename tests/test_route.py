"""hmc's route (hmc_usd.methods.route): pair fixtures → the path each takes and why, from one table."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from hmc_usd.methods.route import PATHS, THRESHOLDS, Route

REPO = Path(__file__).resolve().parents[1]


def ring_cylinder(radius=1.0, height=9.5, rings=15, around=32):
    """A capped cylinder of ``rings`` rings, RiggedSimple's proportions (radius 1, 9.5 tall): the
    shipped model finds a humanoid joint tree in it (score ~0.05, RiggedSimple's 0.055)."""
    a = np.linspace(0, 2 * np.pi, around, endpoint=False)
    v = np.array([[radius * np.cos(t), h, radius * np.sin(t)] for h in np.linspace(0, height, rings) for t in a])
    f = []
    for r in range(rings - 1):
        for k in range(around):
            i, j = r * around + k, r * around + (k + 1) % around
            f += [[i, i + around, j], [j, i + around, j + around]]
    bottom, top = len(v), len(v) + 1
    v = np.vstack([v, [0.0, 0.0, 0.0], [0.0, height, 0.0]])
    last = (rings - 1) * around
    for k in range(around):
        f += [[bottom, k, (k + 1) % around], [top, last + (k + 1) % around, last + k]]
    return v, np.asarray(f, np.int64)


@pytest.fixture(scope="module")
def chars():
    """Rest meshes (vertices, faces): the sample Anny walker and targets, and shapes made here."""
    import fast_simplification
    import trimesh

    from hmc_usd.geometry.proximity import closest_points
    from hmc_usd.usd.read_source import read_source
    from hmc_usd.usd.read_target import read_target
    from hmc_usd.usd.stage import open_stage

    walker = read_source(open_stage(str(REPO / "sample_stages" / "walk_to_tall.usda")), source="/World/Walker",
                         frames="1:2")
    out = {"walker": (walker.rest_vertices, walker.faces)}
    tall = read_target(open_stage(str(REPO / "sample_stages" / "walk_to_tall.usda")), "/World/Tall")
    out["tall"] = (tall.rest_vertices, tall.faces)
    own = read_target(open_stage(str(REPO / "sample_stages" / "walk_self.usda")), "/World/Walker_Target")
    out["walker copy"] = (own.rest_vertices, own.faces)
    v, f = walker.rest_vertices, walker.faces
    out["walker moved"] = (2.0 * v + [3.0, 0.5, -1.0], f)  # the same surface, twice as large, elsewhere
    dv, df = fast_simplification.simplify(v.astype(np.float32), f.astype(np.int32), target_reduction=0.7)
    out["walker re-tessellated"] = (closest_points(v, f, np.asarray(dv, np.float64))[2], np.asarray(df, np.int64))
    # the tall target cut into slabs of faces, each shrunk toward its centre: a build of pieces
    tv, tf = out["tall"]
    band = np.digitize(tv[tf].mean(1)[:, 1], np.quantile(tv[:, 1], np.linspace(0, 1, 9)[1:-1]))
    pv, pf = [], []
    for b in np.unique(band):
        faces = tf[band == b]
        used, inv = np.unique(faces, return_inverse=True)
        pts = tv[used]
        pts = pts.mean(0) + 0.97 * (pts - pts.mean(0))
        pf.append(inv.reshape(-1, 3) + sum(len(p) for p in pv))
        pv.append(pts)
    out["tall build"] = (np.concatenate(pv), np.concatenate(pf))
    out["cylinder"] = ring_cylinder()
    parts = []
    for x in (-0.15, 0.15):
        for z in (-0.5, 0.5):
            leg = trimesh.creation.cylinder(radius=0.05, height=0.5, sections=10)
            leg.apply_translation([x, 0.25, z])
            parts.append(leg)
    body = trimesh.creation.box(extents=[0.4, 0.35, 1.3])
    body.apply_translation([0.0, 0.65, 0.0])
    head = trimesh.creation.box(extents=[0.25, 0.25, 0.35])
    head.apply_translation([0.0, 1.0, 0.75])
    q = trimesh.util.concatenate(parts + [body, head])
    out["quadruped"] = (np.asarray(q.vertices, np.float64), np.asarray(q.faces, np.int64))
    return out


#: (source, target, method options) → (path, heads, fallback, a phrase of the reason)
TABLE = [
    ("walker", "walker copy", {}, ("copy", "none (copy)", "none", "own surface")),
    ("walker", "walker moved", {}, ("copy", "none (copy)", "none", "own surface")),
    ("walker", "walker re-tessellated", {}, ("copy", "none (copy)", "none", "own surface")),
    ("walker", "walker copy", {"copy": False}, ("hmc", "default heads", "none", "both humanoid")),
    ("walker", "tall", {}, ("hmc", "default heads", "none", "both humanoid")),
    ("walker", "tall build", {}, ("hmc", "builds head", "none", "the target is a build")),
    ("tall build", "walker", {}, ("hmc", "builds head", "none", "the source is a build")),
    ("walker", "cylinder", {}, ("nn-transfer", "none (nn-transfer)", "nn-transfer", "target not humanoid (no two feet)")),
    ("walker", "quadruped", {}, ("nn-transfer", "none (nn-transfer)", "nn-transfer", "head not above the feet")),
    ("cylinder", "tall", {}, ("nn-transfer", "none (nn-transfer)", "nn-transfer", "source not humanoid")),
    ("walker", "cylinder", {"fallback": False}, ("hmc", "default heads", "none", "humanoid check off")),
]


@pytest.fixture(scope="module")
def methods():
    from hmc_usd.methods.hmc import HMCMethod

    made = {}

    def get(**opts):
        key = tuple(sorted(opts.items()))
        if key not in made:
            made[key] = HMCMethod(detail=False, **opts)
        return made[key]

    return get


@pytest.mark.parametrize("source, target, opts, expected", TABLE, ids=[f"{s} -> {t} {o or ''}" for s, t, o, _ in TABLE])
def test_route_table(chars, methods, source, target, opts, expected):
    m = methods(**opts)
    route = m.route(*chars[source], *chars[target])
    path, heads, fallback, phrase = expected
    assert (route.path, route.heads, route.fallback) == (path, heads, fallback), route
    assert phrase in route.reason, route
    info = route.as_info()
    assert info["path"] == path and info["reason"] == route.reason
    if path == "hmc":
        # each rest as the rest alignment read it, the refinement verdict: the setups' own
        from hmc_usd.methods.hmc import _rest_note

        build = heads == "builds head"
        assert route.source_rest == _rest_note(m._source_setup(*chars[source], build)[4])
        assert route.target_rest == _rest_note(m._target_setup(*chars[target], build)[3])
        assert route.refinement == "refined" or route.refinement.startswith(("off", "not used"))
    else:
        assert route.source_rest == route.target_rest == route.refinement == ""
    if path == "copy":
        assert route.copy_distance <= THRESHOLDS.copy_distance
    elif m.fallback:
        assert set(route.humanoid) == {"source", "target"}
        bad = {k for k, v in route.humanoid.items() if not v["humanoid"]}
        assert bool(bad) == (path == "nn-transfer")
        for k in bad:
            assert f"{k} not humanoid ({route.humanoid[k]['why']})" in route.reason


def test_thresholds_drive_the_route(chars, monkeypatch):
    """The table is what decides: no copy below a negative copy distance, every pair a non-humanoid
    under a zero humanoid score, and the feet share asked for above what two feet can hold."""
    from hmc_usd.methods import hmc as hmc_mod
    from hmc_usd.methods import humanoid
    from hmc_usd.methods.hmc import HMCMethod

    for change, pair, path in (({"copy_distance": -1.0}, ("walker", "walker copy"), "hmc"),
                               ({"humanoid_score": 0.0}, ("walker", "tall"), "nn-transfer"),
                               ({"humanoid_feet": 0.6}, ("walker", "tall"), "nn-transfer")):
        table = dataclasses.replace(THRESHOLDS, **change)
        for mod in (hmc_mod, humanoid):
            monkeypatch.setattr(mod, "THRESHOLDS", table)
        route = HMCMethod(detail=False).route(*chars[pair[0]], *chars[pair[1]])
        assert route.path == path, (change, route)
    monkeypatch.undo()
    assert HMCMethod(detail=False).route(*chars["walker"], *chars["walker copy"]).path == "copy"


def test_a_model_without_a_part_tree_is_not_checked(tmp_path, chars):
    from hmc_usd.methods.hmc import HMCMethod
    from hmc_usd.model.checkpoint import save_checkpoint
    from hmc_usd.model.hmc import HMC, HMCConfig

    torch.manual_seed(0)
    model = HMC(HMCConfig(levels=1, parts=6, code_dim=16, widths=(16, 16, 16), hidden=32, decoder_hidden=32,
                          part_embed=4))
    path = tmp_path / "tiny.pt"
    save_checkpoint(path, model, meta={"working_vertices": 300, "ratio": 0.6, "eps": 0.01, "name": "tiny"})
    route = HMCMethod(checkpoint=str(path), detail=False).route(*chars["walker"], *chars["cylinder"])
    assert route.path == "hmc" and route.humanoid is None
    assert route.humanoid_check.startswith("skipped") and route.as_info()["humanoidCheck"] == route.humanoid_check


def test_route_is_frozen_and_checked():
    r = Route("copy", "why")
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.path = "hmc"
    with pytest.raises(ValueError, match="path"):
        Route("magic", "why")
    assert set(PATHS) == {"copy", "nn-transfer", "hmc"}
    with pytest.raises(dataclasses.FrozenInstanceError):
        THRESHOLDS.copy_distance = 1.0
    assert THRESHOLDS.as_dict()["feet_heights"] == list(THRESHOLDS.feet_heights)


def test_the_output_records_its_route(chars):
    """info["route"] is the route's record, and the keys the CLI prints are the route's."""
    from hmc_usd.methods.hmc import HMCMethod

    m = HMCMethod(detail=False)
    src, tgt = chars["walker"], chars["tall"]
    frames = np.stack([src[0], src[0] + [0.0, 0.01, 0.0]])
    route = m.route(*src, *tgt)
    out = m.retarget(src[0], src[1], frames, *tgt)
    assert out.info["route"] == route.as_info()
    assert (out.info["heads"], out.info["sourceRest"], out.info["targetRest"], out.info["jointRefinement"],
            out.info["fallback"]) == (route.heads, route.source_rest, route.target_rest, route.refinement, "none")
    assert out.info["humanoidScore"]["target"] == round(route.humanoid["target"]["score"], 4)
    fell = m.retarget(src[0], src[1], frames, *chars["cylinder"])
    assert fell.info["method"] == "nn-transfer" and fell.info["fallback"] == "nn-transfer"
    assert fell.info["fallbackReason"] == fell.info["route"]["reason"]
    assert "sourceRest" not in fell.info  # the model did not run: no rest lines


def test_mixed_routes_in_one_call_each_give_their_own_output(chars):
    """retarget_many onto a copy, another human and a non-humanoid: each output is the one its route
    gives alone, and progress counts the copy and the model's targets one after the other."""
    from hmc_usd.methods.hmc import HMCMethod

    src = chars["walker"]
    frames = np.stack([src[0], src[0] + [0.0, 0.01, 0.0], src[0] + [0.01, 0.0, 0.0]])
    targets = [chars["walker copy"], chars["tall"], chars["cylinder"]]
    seen = []
    m = HMCMethod(detail=False, chunk=2)
    outs = m.retarget_many(src[0], src[1], frames, targets, progress=lambda d, t: seen.append((d, t)))
    assert [o.info["route"]["path"] for o in outs] == ["copy", "hmc", "nn-transfer"]
    for target, out in zip(targets, outs):
        alone = HMCMethod(detail=False, chunk=2).retarget(src[0], src[1], frames, *target)
        np.testing.assert_array_equal(out.part_transforms, alone.part_transforms)
        np.testing.assert_array_equal(out.part_weights, alone.part_weights)
    copy_and_model = [p for p in seen if p[1] == 2 * len(frames)]
    assert copy_and_model[-1] == (2 * len(frames), 2 * len(frames))
    assert [d for d, _ in copy_and_model] == sorted(d for d, _ in copy_and_model)
