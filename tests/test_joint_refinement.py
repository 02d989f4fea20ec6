"""The joint refinement: shape descriptor, ridge fit, and its use by the ``hmc`` method (both sides of a pair or neither)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from hmc_usd.model.joint_refinement import (JointRefinement, _bone_parts, fit_ridge, part_thickness,
                                            shape_descriptor)

REPO = Path(__file__).resolve().parents[1]
CHAIN = (-1, 0, 1)  # a three-part chain: 0 → 1 → 2


def _cylinder(radius, height, sections, segments):
    m = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    m = m.subdivide_to_size(height / segments) if segments > 1 else m
    # along +y, base at y = 0
    v = np.asarray(m.vertices)[:, [0, 2, 1]] + (0.0, height / 2, 0.0)
    return v, np.asarray(m.faces, np.int64)[:, [0, 2, 1]]


def _slow_thickness(rest, faces, labels, joints, parents):
    """Loop over vertices and faces: a vertex weighs a third of each face it is in."""
    va = np.zeros(len(rest))
    for f in faces:
        a = 0.5 * np.linalg.norm(np.cross(rest[f[1]] - rest[f[0]], rest[f[2]] - rest[f[0]]))
        for i in f:
            va[i] += a / 3
    out = []
    for p in range(len(parents)):
        kids = [c for c in range(len(parents)) if parents[c] == p]
        if not kids:
            continue
        u = np.mean([joints[c] for c in kids], 0) - joints[p]
        u /= np.linalg.norm(u)
        num = den = 0.0
        count = 0
        for i, x in enumerate(rest):
            if labels[i] != p:
                continue
            d = x - joints[p]
            d = d - (d @ u) * u
            num += va[i] * (d @ d)
            den += va[i]
            count += 1
        out.append(np.sqrt(num / den) if count >= 3 and den > 0 else 0.0)
    return np.array(out)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("sections", [8, 24])
def test_part_thickness_matches_its_slow_twin(seed, sections):
    rng = np.random.default_rng(seed)
    v, f = _cylinder(0.1, 1.0, sections, 4)
    v = v + rng.normal(0, 0.01, v.shape)
    labels = np.where(v[:, 1] < 0.5, 0, 1)
    labels[rng.random(len(v)) < 0.1] = 2
    joints = np.array([[0.0, 0.0, 0.0], [0.01, 0.5, 0.0], [0.0, 1.0, 0.02]])
    fast = part_thickness(v, f, labels, joints, CHAIN)
    np.testing.assert_allclose(fast, _slow_thickness(v, f, labels, joints, CHAIN), rtol=1e-10, atol=1e-12)
    assert [p for p, _ in _bone_parts(CHAIN)] == [0, 1]


def test_thickness_is_a_cylinders_radius_whatever_its_tessellation():
    """Area weighting: the same surface, tessellated coarsely or finely, gives the same thickness."""
    joints = np.array([[0.0, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 1.0, 0.0]])
    got = []
    for sections, segments in ((16, 1), (64, 8)):
        v, f = _cylinder(0.1, 1.0, sections, segments)
        side = np.abs(np.linalg.norm(v[:, [0, 2]], axis=1) - v[:, [0, 2]].max()) < 0.02  # the side wall only
        labels = np.where(side, np.where(v[:, 1] < 0.5, 0, 1), 2)
        got.append(part_thickness(v, f, labels, joints, CHAIN))
    np.testing.assert_allclose(got[0], got[1], rtol=0.03)
    assert np.all(np.abs(got[1] - 0.1) < 0.005), got


def test_descriptor_shapes_and_bad_input():
    v, f = _cylinder(0.1, 1.0, 12, 2)
    w = np.zeros((len(v), 4))
    w[np.arange(len(v)), (v[:, 1] * 2.99).astype(int)] = 1.0
    joints = np.array([[0.0, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 1.0, 0.0]])
    d = shape_descriptor(v, f, w, joints, CHAIN)
    assert d.shape == (9 + 2 + 2,)
    np.testing.assert_allclose(d[:9], joints.ravel())
    np.testing.assert_allclose(d[-2:], [0.2, 0.2], atol=1e-3)  # width and depth
    with pytest.raises(ValueError, match="weights"):
        shape_descriptor(v, f, w[:-1], joints, CHAIN)
    with pytest.raises(ValueError, match="joints"):
        shape_descriptor(v, f, w, joints[:2], CHAIN)
    with pytest.raises(ValueError, match="rest"):
        part_thickness(v[:, :2], f, np.zeros(len(v), int), joints, CHAIN)


@pytest.mark.parametrize("lam", [1e-6, 0.1, 10.0])
def test_ridge_fit_matches_the_normal_equations_solved_by_lstsq(lam):
    rng = np.random.default_rng(3)
    m, d, levels = 40, 5, 2
    x = rng.normal(size=(m, d)) * rng.uniform(0.5, 3, d) + rng.normal(size=d)
    x[:, 2] = 7.0  # a constant entry: scale 1, its column a constant
    true = rng.normal(size=(levels, d + 1, 9))
    a = np.c_[(x - x.mean(0)) / np.where(x.std(0) > 1e-6, x.std(0), 1.0), np.ones(m)]
    y = np.einsum("md,ldc->mlc", a, true).reshape(m, levels, 3, 3) + rng.normal(0, 1e-3, (m, levels, 3, 3))
    ref = fit_ridge(x, y, CHAIN, lam)
    for k in range(levels):
        aug = np.r_[a, np.sqrt(lam) * np.eye(d + 1)]
        rhs = np.r_[y[:, k].reshape(m, -1), np.zeros((d + 1, 9))]
        np.testing.assert_allclose(ref.coef[k], np.linalg.lstsq(aug, rhs, rcond=None)[0], atol=1e-8)
    if lam < 1e-3:  # next to no shrinkage: the map is recovered
        got = np.stack([ref.corrections(r) for r in x])
        assert np.abs(got - y).max() < 0.01
    with pytest.raises(ValueError, match="lam"):
        fit_ridge(x, y, CHAIN, 0.0)
    with pytest.raises(ValueError, match="descriptors"):
        fit_ridge(x, y[:, :, :2], CHAIN)


def test_save_load_and_range(tmp_path):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(30, 4))
    ref = fit_ridge(x, rng.normal(size=(30, 2, 3, 3)), CHAIN, 1.0, max_z=3.0, meta={"what": "test"})
    ref.save(tmp_path / "r.npz")
    back = JointRefinement.load(tmp_path / "r.npz")
    assert back.parents == CHAIN and back.max_z == 3.0 and back.meta == {"what": "test"}
    np.testing.assert_allclose(back.corrections(x[0]), ref.corrections(x[0]), atol=1e-6)  # float32 coefficients
    assert back.fits(x.mean(0)) and not back.fits(x.mean(0) + 4 * x.std(0))
    np.testing.assert_allclose(back.reach, ref.reach)
    np.testing.assert_allclose(back.typical, np.mean([ref.corrections(r) for r in x], 0), atol=1e-9)
    with pytest.raises(ValueError, match="descriptor"):
        back.corrections(x[0, :3])


def test_a_correction_further_than_any_training_characters_is_not_trusted():
    """Within max_z on every entry, but a combination of them no training character had: the map
    would move a joint further than it moved any of them."""
    rng = np.random.default_rng(1)
    base = rng.normal(size=(200, 1))
    x = np.c_[base, base + 0.05 * rng.normal(size=(200, 1))]  # two entries that go together
    y = np.zeros((200, 1, 3, 3))
    y[:, 0, 1, 0] = 20 * (x[:, 1] - x[:, 0])  # the error follows their difference
    ref = fit_ridge(x, y, CHAIN, 1e-3, max_z=10.0)
    assert all(ref.fits(r) for r in x)
    odd = np.array([1.0, -1.0])  # each entry within 1 std, their difference far outside the training range
    assert np.abs(ref.standardise(odd)).max() < 2 and not ref.fits(odd)


torch = pytest.importorskip("torch")


def _walker():
    from hmc_usd.usd.read_skel import read_skinned
    from hmc_usd.usd.stage import open_stage

    return read_skinned(open_stage(str(REPO / "sample_stages" / "walk_to_tall.usda")), "/World/Walker", times=[1.0])


def test_the_shipped_refinement_brings_the_walkers_joints_nearer_its_rig():
    """The sample Walker (an Anny body in the training rest): every level's refined joint points are
    nearer its rig's joint heads than the heads' own, the knees most of all."""
    from hmc_usd.methods.hmc import HMCMethod

    m = HMCMethod()
    assert m.joint_refinement is not None and m.describe()["jointRefinementChecksum"]
    ch = _walker()
    rest, faces = ch.rest_vertices, ch.faces
    norm, _, _, enc, g = m._target_setup(rest, faces)
    assert g is None
    ref, why = m._refined(rest, faces, enc, False)
    assert ref is not None and why == ""
    names = [n.split("/")[-1] for n in ch.joint_names]  # the part tree's order: part j is joint j
    true = norm.apply(np.asarray(ch.bind_world)[:, :3, 3])
    knees = [names.index("LeftLeg"), names.index("RightLeg")]
    for before, after in zip(enc.joints, ref.joints):
        if before is None:
            continue
        e0 = np.linalg.norm(before[0].double().numpy() - true, axis=1)
        e1 = np.linalg.norm(after[0].double().numpy() - true, axis=1)
        assert e1.mean() < 0.6 * e0.mean(), (e0.mean(), e1.mean())
        assert e1[knees].mean() < 0.6 * e0[knees].mean(), (e0[knees], e1[knees])


def test_a_pair_is_refined_on_both_sides_or_neither(monkeypatch):
    from hmc_usd.methods.hmc import HMCMethod

    ch = _walker()
    rest, faces = ch.rest_vertices, ch.faces
    other = rest * (1.0, 1.1, 1.0)  # a taller copy: another character
    frames = np.stack([rest, rest + (0.02, 0.0, 0.0)])
    m = HMCMethod(fallback=False, detail=False, copy=False)  # rest → rest would take the copy route
    outs = m.retarget_many(rest, faces, frames, [(other, faces), (rest, faces)])
    assert [o.info["jointRefinement"] for o in outs] == ["refined", "refined"]
    off = HMCMethod(fallback=False, detail=False, joint_refinement=False)
    plain = off.retarget(rest, faces, frames, other, faces)
    assert plain.info["jointRefinement"] == "off" and off.describe()["jointRefinementChecksum"] == ""
    assert not np.allclose(outs[0].part_transforms, plain.part_transforms)
    # the target outside the fit's range: neither side is refined, the output is the unrefined one
    base = HMCMethod._refined

    def outside(self, r, f, enc, build):
        return (None, "is outside its range") if r is other else base(self, r, f, enc, build)

    monkeypatch.setattr(HMCMethod, "_refined", outside)
    one = HMCMethod(fallback=False, detail=False).retarget(rest, faces, frames, other, faces)
    assert one.info["jointRefinement"] == "not used: the target is outside its range"
    np.testing.assert_array_equal(one.part_transforms, plain.part_transforms)


def test_refinement_goes_with_the_shipped_weights_only(tmp_path):
    from hmc_usd.errors import BadInputError
    from hmc_usd.methods.hmc import HMCMethod
    from hmc_usd.model.checkpoint import load_default, save_checkpoint

    model, _ = load_default()
    with torch.no_grad():
        next(p for n, p in model.named_parameters() if ".skin." in n).add_(1e-3)
    mine = tmp_path / "mine.pt"
    save_checkpoint(mine, model, meta={"working_vertices": 2500, "ratio": 0.6, "eps": 0.01})
    assert HMCMethod(checkpoint=str(mine)).joint_refinement is None
    with pytest.raises(BadInputError, match="joint_refinement needs the shipped weights"):
        HMCMethod(checkpoint=str(mine), joint_refinement="true")


def test_a_refinement_fitted_on_other_weights_is_not_loaded(tmp_path, monkeypatch):
    """Re-shipped weights with the old refinement beside them: it was fitted to other joint points."""
    from hmc_usd.model import joint_refinement as jr
    from hmc_usd.model import records
    from hmc_usd.model.records import default_sha256, refinement_path

    shipped = JointRefinement.load(refinement_path("default"))
    assert shipped.meta["model_sha256"] == default_sha256()
    parents = shipped.parents
    assert jr.load_default_refinement(parents, "default", default_sha256()) is not None
    assert jr.load_default_refinement(parents, "default", "0" * 64) is None
    assert jr.load_default_refinement(parents[:-1], "default") is None  # another part tree
    monkeypatch.setattr(records, "refinement_path", lambda heads="default": tmp_path / "absent.npz")
    assert jr.load_default_refinement(parents, "default") is None


def test_the_fit_script_writes_a_refinement_the_method_loads(tmp_path, monkeypatch):
    """scripts/fit_joint_refinement.py end to end on a few characters of the data cache (skipped without it)."""
    import importlib.util

    from hmc_usd.data import splits
    from hmc_usd.data.characters import character_dir

    cache = REPO / ".cache" / "hmc_data"
    names = {s: splits.characters(s)[:3] for s in ("train", "test")}
    if not all((character_dir(cache) / f"{n}.npz").is_file() for v in names.values() for n in v):
        pytest.skip("no data cache (hmc-usd data build)")
    spec = importlib.util.spec_from_file_location("fit_joint_refinement", REPO / "scripts" / "fit_joint_refinement.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    monkeypatch.setattr(script.splits, "characters", lambda split: names[split])
    out = tmp_path / "r.npz"
    assert script.main(["--variants", "1", "--lam", "1.0", "--cache-dir", str(cache), "-o", str(out)]) == 0
    ref = JointRefinement.load(out)
    assert ref.meta["samples"] == 6 and ref.meta["heads"] == "default" and ref.meta["test_errors"]["refined"]["mean"] > 0
    assert ref.coef.shape[0] == 2 and np.isfinite(ref.reach).all() and 0 < ref.max_rest_degrees < 90
