"""Humanoid detection (template distance of the model's joint tree) and HMC's nn-transfer fallback."""

import numpy as np
import pytest

from hmc_usd.methods import humanoid


def test_template_distance_is_translation_invariant_and_checks_shapes():
    t = humanoid.load_template()
    j = t["joints"]
    assert j.shape == (31, 3)
    assert humanoid.template_distance(j, j) == 0.0
    assert humanoid.template_distance(j + [0.3, -0.2, 0.1], j) == pytest.approx(0.0, abs=1e-12)
    moved = j.copy()
    moved[list(humanoid.BODY_JOINTS)[-1]] += [0.0, 0.0, 1.0]  # one leg joint far forward
    assert humanoid.template_distance(moved, j) > 0.2
    arms = j.copy()
    arms[9:16] += [0.0, 0.5, 0.0]  # arms raised: not scored (any rest pose)
    assert humanoid.template_distance(arms, j) == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError):
        humanoid.template_distance(j[:5], j)
    with pytest.raises(ValueError):
        humanoid.template_distance(np.full_like(j, np.nan), j)


def test_shipped_template_matches_shipped_model():
    import json

    t = humanoid.load_template()
    meta = json.loads((humanoid.TEMPLATE_PATH.parent / "hmc_default.json").read_text())
    assert t["model_sha256"] == meta["sha256"]
    assert t["threshold"] == humanoid.THRESHOLD
    assert t["build_distance_max"] < t["threshold"]


class _Fake:
    """Stands in for HMCMethod: records whether the wrapped retarget ran."""

    fallback = True
    ran = False

    def __init__(self, parents=None):
        from types import SimpleNamespace

        parents = humanoid.load_template()["part_parents"] if parents is None else parents
        self.model = SimpleNamespace(config=SimpleNamespace(part_parents=tuple(parents)))
        self.prepared = []

    def _prepare(self, rest, faces):
        self.prepared.append(len(rest))
        return None

    @humanoid.with_fallback
    def retarget(self, source_rest, source_faces, source_frames, target_rest, target_faces, progress=None):
        from hmc_usd.structures import MethodOutput

        self.ran = True
        T = len(source_frames)
        return MethodOutput(np.repeat(target_rest[None], T, 0), np.ones((len(target_rest), 1), np.float32),
                            np.tile(np.eye(4), (T, 1, 1, 1)), {"method": "fake"})


def _box(n=6):
    g = np.linspace(0, 1, n)
    v = np.array([[x, y, z] for x in g for y in g for z in (0.0, 0.3)])
    from scipy.spatial import ConvexHull

    h = ConvexHull(v)
    return v, h.simplices.astype(np.int64)


def test_fallback_runs_nn_transfer_for_a_non_humanoid(monkeypatch):
    v, f = _box()
    frames = np.stack([v, v + [0.0, 0.1, 0.0]])
    t = humanoid.load_template()
    calls = []

    def joints(method, rest, faces):
        method._prepare(rest, faces)
        method._prepare(rest, faces)  # the second call is served from the wrapper's cache
        calls.append(len(rest))
        return t["joints"] + (0.0 if len(calls) == 1 else np.random.default_rng(0).normal(0, 0.5, (31, 3)))

    monkeypatch.setattr(humanoid, "character_joints", joints)
    m = _Fake()
    out = m.retarget(v, f, frames, v, f)
    assert not m.ran
    assert m.prepared == [len(v)]  # source and target are the same arrays here: prepared once
    assert "_prepare" not in vars(m)  # the cache is gone after the call
    assert out.info["fallback"] == "nn-transfer"
    assert out.info["fallbackReason"] == "target not humanoid"
    assert out.info["humanoidScore"]["source"] == 0.0 and out.info["humanoidScore"]["target"] > t["threshold"]
    assert out.info["method"] == "nn-transfer"
    # both humanoid: the wrapped method's own output, with the scores recorded
    monkeypatch.setattr(humanoid, "character_joints", lambda method, rest, faces: t["joints"])
    m = _Fake()
    out = m.retarget(v, f, frames, v, f)
    assert m.ran and out.info["fallback"] == "none" and out.info["method"] == "fake"
    # fallback off: no scoring at all
    monkeypatch.setattr(humanoid, "character_joints", lambda *a: pytest.fail("scored with fallback off"))
    m = _Fake()
    m.fallback = False
    assert m.retarget(v, f, frames, v, f).info == {"method": "fake"}
    # a model with another part tree is not checked
    m = _Fake(parents=(-1, 0, 1))
    out = m.retarget(v, f, frames, v, f)
    assert m.ran and out.info["humanoidCheck"].startswith("skipped")


def test_shipped_model_scores_creatures_out_and_a_training_human_in():
    pytest.importorskip("torch")
    from hmc_usd.data import creatures
    from hmc_usd.methods.hmc import HMCMethod

    m = HMCMethod()
    assert m.fallback is True and HMCMethod(fallback="false").fallback is False
    for kind, name in (("quadruped", "dog"), ("snake", "viper")):
        c = creatures.build(kind, name)
        s = humanoid.humanoid_score(m, c.vertices, c.faces)
        assert not s["humanoid"], (name, s)
    from hmc_usd.data.characters import character_dir, load_character

    path = character_dir() / "human_0000.npz"
    if not path.is_file():
        pytest.skip("training character cache absent")
    ch = load_character(path)
    s = humanoid.humanoid_score(m, ch.vertices.astype(np.float64), ch.faces.astype(np.int64))
    assert s["humanoid"] and s["score"] < 0.5 * s["threshold"], s
