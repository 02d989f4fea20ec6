"""The hmc method's inference path (with a small untrained model) and checkpoint safety."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

torch = pytest.importorskip("torch")

from hmc_usd.errors import BadInputError, HmcError  # noqa: E402
from hmc_usd.geometry.skinning import lbs  # noqa: E402
from hmc_usd.model.checkpoint import load_model, read_checkpoint, save_checkpoint, sha256  # noqa: E402
from hmc_usd.model.hmc import HMC, HMCConfig  # noqa: E402


def _tiny_checkpoint(tmp_path, levels=1):
    torch.manual_seed(0)
    model = HMC(HMCConfig(levels=levels, parts=6, code_dim=16, widths=(16, 16, 16), hidden=32,
                          decoder_hidden=32, part_embed=4))
    path = tmp_path / f"tiny{levels}.pt"
    digest = save_checkpoint(path, model, meta={"working_vertices": 300, "ratio": 0.6, "eps": 0.01, "name": "tiny"})
    return path, digest


def _character(subdiv=3, stretch=(0.4, 1.0, 0.3)):
    m = trimesh.creation.icosphere(subdivisions=subdiv)
    return np.asarray(m.vertices) * stretch, np.asarray(m.faces, dtype=np.int64)


@pytest.mark.parametrize("levels", [0, 1])
def test_hmc_method_output_is_an_lbs_rig(tmp_path, levels):
    from hmc_usd.methods.hmc import HMCMethod

    path, _ = _tiny_checkpoint(tmp_path, levels)
    s_rest, s_faces = _character(3)
    t_rest, t_faces = _character(4, (0.5, 1.6, 0.3))
    t_rest = t_rest + [2.0, 0.0, 0.0]
    rng = np.random.default_rng(0)
    frames = s_rest[None] + 0.02 * rng.normal(size=(5,) + s_rest.shape)
    method = HMCMethod(checkpoint=str(path), chunk=2, detail=False)
    seen = []
    out = method.retarget(s_rest, s_faces, frames, t_rest, t_faces, progress=lambda d, t: seen.append((d, t)))
    handles = 6 * (levels + 1)
    assert out.points.shape == (5, len(t_rest), 3)
    assert out.part_weights.shape == (len(t_rest), handles)
    assert out.part_transforms.shape == (5, handles, 4, 4)
    np.testing.assert_allclose(out.part_weights.sum(1), 1.0, atol=1e-5)
    assert (np.count_nonzero(out.part_weights, axis=1) <= method.influences).all()
    # The points are the LBS of the returned rig on the full-resolution target.
    np.testing.assert_allclose(out.points, lbs(t_rest, out.part_weights.astype(np.float64), out.part_transforms),
                               atol=1e-5 * np.ptp(t_rest[:, 1]))
    # Part transforms are rigid (rotation + translation) in the canonical frame.
    r = out.part_transforms[..., :3, :3]
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=1e-4)
    assert seen[-1] == (5, 5)
    assert out.info["modelChecksum"] == sha256(path)


def test_detail_transfer_on_top_of_the_rig(tmp_path):
    """detail=True (the default): the points are the rig plus the transferred detail; with the
    source's own mesh as the target they are the source frames (noise no rig holds included)."""
    from hmc_usd.methods.hmc import HMCMethod

    path, _ = _tiny_checkpoint(tmp_path, 1)
    s_rest, s_faces = _character(3)
    rng = np.random.default_rng(0)
    frames = s_rest[None] + 0.02 * rng.normal(size=(4,) + s_rest.shape)
    with_detail = HMCMethod(checkpoint=str(path), chunk=3)
    rig_only = HMCMethod(checkpoint=str(path), chunk=3, detail=False)
    assert with_detail.describe()["detail"] and not rig_only.describe()["detail"]
    out = with_detail.retarget(s_rest, s_faces, frames, s_rest, s_faces)
    plain = rig_only.retarget(s_rest, s_faces, frames, s_rest, s_faces)
    assert out.streamed and plain.detail is None
    rig = lbs(s_rest, out.part_weights.astype(np.float64), out.part_transforms)
    np.testing.assert_allclose(out.part_transforms, plain.part_transforms)
    np.testing.assert_allclose(out.frame_points(1, 3), rig[1:3] + out.detail(1, 3), atol=1e-9)
    height = np.ptp(s_rest[:, 1])
    err = np.linalg.norm(out.points - frames, axis=-1).mean() / height
    err_rig = np.linalg.norm(plain.points - frames, axis=-1).mean() / height
    assert err < 1e-4 < 0.1 * err_rig, (err, err_rig)
    assert 0 < out.info["detailMax"] < height
    # A target elsewhere and larger: offsets scale with its height, the rig is unchanged.
    t_rest = 2.0 * s_rest + [3.0, 0.0, 0.0]
    far = with_detail.retarget(s_rest, s_faces, frames, t_rest, s_faces)
    np.testing.assert_allclose(far.detail(0, 4), 2.0 * out.detail(0, 4), atol=1e-5 * height)
    with pytest.raises(BadInputError, match="detail_sigma"):
        HMCMethod(checkpoint=str(path), detail_sigma=-1)
    with pytest.raises(BadInputError, match="detail must be true or false"):
        HMCMethod(checkpoint=str(path), detail="maybe")



def test_several_targets_and_cached_setups_give_each_targets_own_output(tmp_path):
    """retarget_many onto two targets, and again on the same instance (every setup, final rig and
    detail match served from its cache), gives bit for bit what a fresh instance gives each target
    alone: what a batch worker writes is what ``hmc-usd retarget`` writes."""
    from hmc_usd.methods.hmc import HMCMethod

    path, _ = _tiny_checkpoint(tmp_path, 1)
    s_rest, s_faces = _character(3)
    targets = [(_character(4, (0.5, 1.6, 0.3))[0] + [2.0, 0.0, 0.0], _character(4)[1]),
               _character(3, (0.3, 1.2, 0.4))]
    rng = np.random.default_rng(1)
    shots = [s_rest[None] + 0.02 * rng.normal(size=(5,) + s_rest.shape) for _ in range(2)]
    worker = HMCMethod(checkpoint=str(path), chunk=2)
    for frames in shots:
        many = worker.retarget_many(s_rest, s_faces, frames, targets)
        for (t_rest, t_faces), got in zip(targets, many):
            alone = HMCMethod(checkpoint=str(path), chunk=2).retarget(s_rest, s_faces, frames, t_rest, t_faces)
            assert np.array_equal(got.part_weights, alone.part_weights)
            assert np.array_equal(got.part_transforms, alone.part_transforms)
            assert np.array_equal(got.points, alone.points)
            assert got.info["detailMax"] == alone.info["detailMax"]
    hits = {kind: n for kind, (n, _) in worker.cache_stats.items()}
    misses = {kind: n for kind, (_, n) in worker.cache_stats.items()}
    assert misses["target"] == misses["rig"] == misses["detail-match"] == 2 and misses["source"] == 1
    assert hits["rig"] == hits["detail-match"] == 2 and hits["source-rig"] == 1
    # each target's setup: built once, by its route (HMCMethod.route), then served to the retarget
    # that follows and to both of the second shot's
    assert hits["target"] == 6

def test_checkpoint_round_trip_and_tamper_refused(tmp_path):
    path, digest = _tiny_checkpoint(tmp_path)
    model, meta = load_model(path, expected_sha256=digest)
    assert meta["working_vertices"] == 300 and not model.training
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    bad = tmp_path / "tampered.pt"
    bad.write_bytes(bytes(data))
    with pytest.raises(HmcError, match="checksum mismatch"):
        load_model(bad, expected_sha256=digest)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(BadInputError, match="not a loadable"):
        read_checkpoint(junk)


def test_checkpoint_with_pickled_code_is_refused(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    path = tmp_path / "evil.pt"
    torch.save({"format": "hmc-usd/1", "x": Evil()}, path)
    with pytest.raises(BadInputError, match="not a loadable"):
        read_checkpoint(path)


def test_shipped_default_model_loads_offline_and_is_the_default_method():
    """The installed package carries its weights, checked against the recorded checksum."""
    import json

    from hmc_usd.methods import DEFAULT_METHOD, get_method
    from hmc_usd.model.checkpoint import default_paths, load_default

    weights, record = default_paths()
    assert weights.is_file() and record.is_file(), "hmc_usd/model/weights/hmc_default.{pt,json} must ship"
    info = json.loads(record.read_text())
    assert sha256(weights) == info["sha256"]
    assert weights.stat().st_size <= 20e6
    model, meta = load_default()
    assert meta["sha256"] == info["sha256"] and not model.training
    assert DEFAULT_METHOD == "hmc"
    method = get_method()
    assert method.name == "hmc" and method.describe()["modelChecksum"] == info["sha256"]


def test_weightless_settings_can_be_overridden_per_call(tmp_path):
    from hmc_usd.methods.hmc import HMCMethod

    torch.manual_seed(1)
    model = HMC(HMCConfig(levels=0, parts=6, code_dim=16, widths=(16, 16, 16), hidden=32, decoder_hidden=32,
                          part_embed=4, translation="fk", part_parents=(-1, 0, 1, 0, 3), root_travel="hip"))
    path = tmp_path / "fk.pt"
    save_checkpoint(path, model, meta={"working_vertices": 300, "ratio": 0.6, "eps": 0.01, "name": "fk"})
    s_rest, s_faces = _character(3)
    t_rest, t_faces = _character(3, (0.5, 1.6, 0.3))
    rng = np.random.default_rng(0)
    frames = s_rest[None] + [0.3, 0.0, 0.0] + 0.02 * rng.normal(size=(3,) + s_rest.shape)
    fk = HMCMethod(checkpoint=str(path))
    plain = HMCMethod(checkpoint=str(path), translation="decoder", root_travel="copy")
    assert (fk.describe()["translation"], plain.describe()["translation"]) == ("fk", "decoder")
    assert plain.describe()["rootTravel"] == "copy"
    a = fk.retarget(s_rest, s_faces, frames, t_rest, t_faces).points
    b = plain.retarget(s_rest, s_faces, frames, t_rest, t_faces).points
    assert np.abs(a - b).max() > 1e-4  # the settings reach the model
    with pytest.raises(BadInputError, match="translation must be"):
        HMCMethod(checkpoint=str(path), translation="ik")
    sharp = HMCMethod(checkpoint=str(path), rotation_sharpness="4")  # as eval's NAME:key=value passes it
    assert sharp.describe()["rotationSharpness"] == 4.0 and fk.describe()["rotationSharpness"] == 1.0
    bent = s_rest[None] + 0.02 * rng.normal(size=(3,) + s_rest.shape)
    assert np.abs(sharp.retarget(s_rest, s_faces, bent, t_rest, t_faces).points
                  - fk.retarget(s_rest, s_faces, bent, t_rest, t_faces).points).max() > 1e-6
    with pytest.raises(BadInputError, match="rotation_sharpness must be a number"):
        HMCMethod(checkpoint=str(path), rotation_sharpness="sharp")
    with pytest.raises(BadInputError, match="rotation_sharpness must be > 0"):
        HMCMethod(checkpoint=str(path), rotation_sharpness=0)
    assert HMCMethod(checkpoint=str(path), joint_source="coarsest").describe()["jointSource"] == "coarsest"
    with pytest.raises(BadInputError, match="joint_source must be"):
        HMCMethod(checkpoint=str(path), joint_source="finest")


def test_densify_option_is_parsed_strictly(tmp_path):
    from hmc_usd.methods.hmc import HMCMethod

    path, _ = _tiny_checkpoint(tmp_path)
    assert HMCMethod(checkpoint=str(path)).densify is True  # the default
    assert HMCMethod(checkpoint=str(path), densify="false").densify is False
    assert HMCMethod(checkpoint=str(path), densify="1").densify is True
    with pytest.raises(BadInputError, match="densify must be true or false"):
        HMCMethod(checkpoint=str(path), densify="on")


def _bending(rest, t_count=4):
    """Frames of ``rest`` bent about x = 0 at y = 0 (two bones, smooth weights) plus a wobble no rig holds."""
    from scipy.spatial.transform import Rotation

    w_top = 1.0 / (1.0 + np.exp(-rest[:, 1] / 0.15))
    frames = []
    for k in range(t_count):
        r = Rotation.from_euler("x", 0.35 * k).as_matrix()
        bent = rest @ r.T
        frames.append((1 - w_top)[:, None] * rest + w_top[:, None] * bent
                      + 0.01 * np.sin(7 * rest[:, [2, 0, 1]] + k))
    return np.stack(frames)


def _retessellated(rest, faces, seed=0):
    """The same surface, other vertices: one midpoint subdivision, every vertex slid along the surface
    and projected back; (vertices, faces, face index, barycentric) on the original."""
    from hmc_usd.data.remesh import midpoint_subdivide
    from hmc_usd.geometry.proximity import closest_points

    v, f, _ = midpoint_subdivide(rest, faces)
    moved = v + np.random.default_rng(seed).normal(0, 0.01, v.shape)
    face, bary, proj, _ = closest_points(rest, faces, moved)
    return proj, f, face, bary


@pytest.mark.parametrize("target", ["copy", "moved copy", "re-tessellated"])
def test_copy_route_equals_the_source_motion_at_least_as_well_as_nn_transfer(tmp_path, target):
    """A target on the source's own surface takes the copy route: the source's motion through each
    vertex's exact closest point (rig lifted barycentrically + detail interpolated over the triangle),
    never worse than nn-transfer's copy of it; an untrained model's rig does not matter there."""
    from hmc_usd.methods.hmc import HMCMethod
    from hmc_usd.methods.nn_transfer import NNTransfer

    path, _ = _tiny_checkpoint(tmp_path, 1)
    s_rest, s_faces = _character(3)
    frames = _bending(s_rest)
    if target == "re-tessellated":
        t_rest, t_faces, face, bary = _retessellated(s_rest, s_faces)
        gt = np.einsum("vk,tvkd->tvd", bary, frames[:, s_faces[face]])
    else:
        t_rest, t_faces, gt = s_rest, s_faces, frames
        if target == "moved copy":  # another place, another size: the motion scales with it
            t_rest, gt = 2.0 * s_rest + [3.0, 0.0, -1.0], 2.0 * frames + [3.0, 0.0, -1.0]
    height = np.ptp(t_rest[:, 1])
    out = HMCMethod(checkpoint=str(path), chunk=3).retarget(s_rest, s_faces, frames, t_rest, t_faces)
    assert out.info["route"]["path"] == "copy" and out.info["heads"] == "none (copy)"
    nn = NNTransfer().retarget(s_rest, s_faces, frames, t_rest, t_faces)
    err = np.linalg.norm(out.points - gt, axis=-1).mean() / height
    err_nn = np.linalg.norm(nn.points - gt, axis=-1).mean() / height
    assert err <= err_nn, (err, err_nn)
    assert err < (1e-5 if target != "re-tessellated" else 2e-3), err
    # the rig layer is an LBS rig of the returned weights and transforms; the points add the detail
    np.testing.assert_allclose(out.frame_points(0, 2), lbs(t_rest, out.part_weights.astype(np.float64),
                                                            out.part_transforms[:2]) + out.detail(0, 2), atol=1e-6)
    # copy=false: the model's own path, whose untrained rig is far from the motion
    off = HMCMethod(checkpoint=str(path), chunk=3, copy=False).retarget(s_rest, s_faces, frames, t_rest, t_faces)
    assert off.info["route"]["path"] == "hmc"


def test_real_copy_cases_hmc_no_worse_than_nn_transfer():
    """CesiumMan (shipped model) onto its own surface re-tessellated: hmc <= nn-transfer PMD."""
    from pathlib import Path

    real = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "CesiumMan.usda"
    if not real.is_file():
        pytest.skip("real data absent")
    from hmc_usd.methods.hmc import HMCMethod
    from hmc_usd.methods.nn_transfer import NNTransfer
    from hmc_usd.usd.read_source import read_source
    from hmc_usd.usd.stage import open_stage

    src = read_source(open_stage(str(real)), frames="1:60x6")
    t_rest, t_faces, face, bary = _retessellated(src.rest_vertices, src.faces)
    gt = np.einsum("vk,tvkd->tvd", bary, src.frames[:, src.faces[face]])
    height = np.ptp(t_rest[:, 1])
    pmd = {}
    for name, m in (("hmc", HMCMethod()), ("nn-transfer", NNTransfer())):
        out = m.retarget(src.rest_vertices, src.faces, src.frames, t_rest, t_faces)
        pmd[name] = np.linalg.norm(out.points - gt, axis=-1).mean() / height
    assert pmd["hmc"] <= pmd["nn-transfer"], pmd
    # RiggedSimple's own copy: its cap corners are stored three times (hard edges) and its own
    # skinning moves the copies apart; the copy route tells them apart by their normals
    simple = read_source(open_stage(str(real.with_name("RiggedSimple.usda"))), frames="1:60x6")
    out = HMCMethod().retarget(simple.rest_vertices, simple.faces, simple.frames, simple.rest_vertices, simple.faces)
    assert out.info["route"]["path"] == "copy"
    err = np.linalg.norm(out.points - simple.frames, axis=-1).max() / np.ptp(simple.rest_vertices[:, 1])
    assert err < 1e-6, err
