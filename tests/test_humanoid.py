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
    from hmc_usd.methods.route import THRESHOLDS

    assert humanoid.THRESHOLD == THRESHOLDS.humanoid_score  # one table
    assert t["build_distance_max"] < t["threshold"]


def _union(*meshes):
    import trimesh

    return trimesh.util.concatenate(list(meshes))


def _figure(legs_apart=0.08, arms=True, dress=False):
    """A stick humanoid (Y up, 1.8 tall): two legs, a torso, a head, arms out (T)."""
    import trimesh

    parts = []
    for side in (-1, 1):
        leg = trimesh.creation.cylinder(radius=0.06, height=0.85, sections=12)
        leg.apply_translation([side * legs_apart, 0.425, 0.0])
        parts.append(leg)
    torso = trimesh.creation.box(extents=[0.36, 0.65, 0.22])
    torso.apply_translation([0.0, 0.85 + 0.325, 0.0])
    head = trimesh.creation.icosphere(subdivisions=2, radius=0.13)
    head.apply_translation([0.0, 1.67, 0.0])
    parts += [torso, head]
    if arms:
        arm = trimesh.creation.box(extents=[1.5, 0.1, 0.1])
        arm.apply_translation([0.0, 1.42, 0.0])
        parts.append(arm)
    if dress:
        skirt = trimesh.creation.cone(radius=0.3, height=0.5, sections=16)
        skirt.apply_transform(trimesh.transformations.rotation_matrix(np.pi, [1, 0, 0]))
        skirt.apply_translation([0.0, 0.9, 0.0])
        parts.append(skirt)
    m = _union(*parts)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def _quadruped():
    import trimesh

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
    m = _union(*(parts + [body, head]))
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


@pytest.mark.parametrize("legs_apart", [0.08, 0.2])
@pytest.mark.parametrize("arms", [True, False])
def test_body_shape_of_a_standing_figure_is_humanoid(legs_apart, arms):
    v, f = _figure(legs_apart, arms)
    shape = humanoid.body_shape(v, f)
    assert shape["feet"] == pytest.approx(0.5, abs=0.02), shape
    assert shape["stack"] < 0.02, shape
    assert humanoid.shape_verdict(shape) == ""
    # the same figure turned about Y, moved and scaled: the same shape (unit height, horizontal only)
    r = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    turned = humanoid.body_shape(3.0 * v @ r.T + [5.0, -2.0, 1.0], f)
    assert turned["feet"] == pytest.approx(shape["feet"], abs=1e-6)
    assert turned["stack"] == pytest.approx(shape["stack"], abs=1e-6)


def test_body_shape_keeps_feet_below_a_dress():
    v, f = _figure(dress=True)
    assert humanoid.shape_verdict(humanoid.body_shape(v, f)) == ""


def test_body_shape_rejects_a_cylinder_a_box_a_lying_snake_and_a_quadruped():
    import trimesh

    cyl = trimesh.creation.cylinder(radius=0.1, height=9.5, sections=16)  # RiggedSimple's proportions
    box = trimesh.creation.box(extents=[0.4, 0.9, 0.3])  # a crate
    snake = trimesh.creation.capsule(height=4.0, radius=0.1, count=[12, 12])  # lying along Z
    for name, (v, f) in {"cylinder": (cyl.vertices, cyl.faces), "box": (box.vertices, box.faces),
                         "snake": (snake.vertices, snake.faces)}.items():
        shape = humanoid.body_shape(np.asarray(v, np.float64), np.asarray(f, np.int64))
        assert shape["feet"] < 0.2, (name, shape)
        assert "no two feet" in humanoid.shape_verdict(shape), name
    v, f = _quadruped()
    shape = humanoid.body_shape(v, f)
    assert shape["feet"] >= 0.2  # four feet: two of them count
    assert shape["stack"] > 0.5 and humanoid.shape_verdict(shape) == "head not above the feet", shape


def test_body_shape_on_the_real_characters():
    """RiggedSimple (a 9.5 m cylinder) has no two feet; CesiumMan and RiggedFigure stand like humanoids."""
    from pathlib import Path

    real = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
    if not (real / "RiggedSimple.usda").is_file():
        pytest.skip("real data absent")
    from hmc_usd.usd.read_source import read_source
    from hmc_usd.usd.stage import open_stage

    for name, ok in (("RiggedSimple", False), ("CesiumMan", True), ("RiggedFigure", True)):
        src = read_source(open_stage(str(real / f"{name}.usda")), frames="1:2")
        assert (humanoid.shape_verdict(humanoid.body_shape(src.rest_vertices, src.faces)) == "") == ok, name


def test_shipped_model_scores_creatures_out_and_a_training_human_in():
    pytest.importorskip("torch")
    from hmc_usd.data import creatures
    from hmc_usd.methods.hmc import HMCMethod

    m = HMCMethod()
    assert m.fallback is True and HMCMethod(fallback="false").fallback is False
    for kind, name in (("quadruped", "dog"), ("snake", "viper")):
        c = creatures.build(kind, name)
        s = humanoid.humanoid_score(m, c.vertices, c.faces)
        assert not s["humanoid"] and s["why"], (name, s)
    from hmc_usd.data.characters import character_dir, load_character

    path = character_dir() / "human_0000.npz"
    if not path.is_file():
        pytest.skip("training character cache absent")
    ch = load_character(path)
    s = humanoid.humanoid_score(m, ch.vertices.astype(np.float64), ch.faces.astype(np.int64))
    assert s["humanoid"] and s["score"] < 0.5 * s["threshold"], s
