"""hmc_usd.gltf: the container, accessors, samplers (against a slow twin) and the spec's skinning (hand values)."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from hmc_usd import gltf as G

from gltf_fixtures import REST, _trs, chain_character


def _rodrigues(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(deg)
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def _sample_slow(ch: G.Channel, t: float) -> np.ndarray:
    """The glTF spec's sampler, one time at a time, written out plainly."""
    times = list(ch.times)
    cubic = ch.interpolation == "CUBICSPLINE"
    value = (lambda k: ch.values[k][1]) if cubic else (lambda k: ch.values[k])
    if len(times) == 1 or t <= times[0]:
        out = np.array(value(0), float)
    elif t >= times[-1]:
        out = np.array(value(len(times) - 1), float)
    else:
        k = max(i for i in range(len(times)) if times[i] <= t)
        u = (t - times[k]) / (times[k + 1] - times[k])
        if ch.interpolation == "STEP":
            out = np.array(value(k), float)
        elif cubic:
            d = times[k + 1] - times[k]
            h00, h10, h01, h11 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2
            out = h00 * value(k) + h10 * d * ch.values[k][2] + h01 * value(k + 1) + h11 * d * ch.values[k + 1][0]
        elif ch.path == "rotation":
            a, b = np.array(value(k), float), np.array(value(k + 1), float)
            if a @ b < 0:
                b = -b
            th = np.arccos(min(1.0, a @ b))
            out = a + u * (b - a) if th < 1e-3 else (np.sin((1 - u) * th) * a + np.sin(u * th) * b) / np.sin(th)
        else:
            out = (1 - u) * np.array(value(k), float) + u * np.array(value(k + 1), float)
    if ch.path == "rotation":
        out = out / np.linalg.norm(out)
    return out


@pytest.mark.parametrize("interp,path,keys", list(itertools.product(("LINEAR", "STEP", "CUBICSPLINE"),
                                                             ("translation", "rotation", "scale"), (1, 2, 5))))
def test_sample_channel_matches_slow_twin(interp, path, keys):
    rng = np.random.default_rng(keys * 7 + len(interp))
    times = np.sort(rng.uniform(0, 2, keys)) if keys > 1 else np.array([0.7])
    width = 4 if path == "rotation" else 3
    vals = rng.normal(size=(keys, 3, width) if interp == "CUBICSPLINE" else (keys, width))
    if path == "rotation":
        if interp == "CUBICSPLINE":
            vals[:, 1] /= np.linalg.norm(vals[:, 1], axis=1, keepdims=True)
            vals[:, [0, 2]] *= 0.1
        else:
            vals /= np.linalg.norm(vals, axis=1, keepdims=True)
    ch = G.Channel(node=0, path=path, times=times, values=vals, interpolation=interp)
    ts = np.r_[times[0] - 0.3, times, times[-1] + 0.2, rng.uniform(times[0], times[-1], 9)]
    fast = G.sample_channel(ch, ts)
    for t, f in zip(ts, fast):
        slow = _sample_slow(ch, float(t))
        if path == "rotation" and f @ slow < 0:  # q and -q are one rotation
            slow = -slow
        np.testing.assert_allclose(f, slow, atol=1e-9)
        np.testing.assert_allclose(G.sample_channel(ch, float(t)), f, atol=1e-12)


def test_rest_pose_is_the_bind_pose_and_the_skinned_node_matrix_is_ignored(tmp_path):
    char = G.read_gltf(chain_character(tmp_path / "chain.glb"))
    body, hat = char.pieces
    assert body.skin == 0 and hat.skin is None
    posed = G.posed_points(char)
    np.testing.assert_allclose(posed[0], body.points, atol=1e-6)  # IBMs are the joints' inverse rest world
    # the hat: Armature · Hips · Spine · Head · HatSocket · Hat, multiplied out here
    m = np.eye(4)
    for n in ("Armature", "Hips", "Spine", "Head", "HatSocket"):
        m = m @ _trs(*REST[n])
    m = m @ _trs([0.1, 0, 0.2], [0, 0, 0, 1], [1, 1, 1])
    np.testing.assert_allclose(posed[1], hat.points @ m[:3, :3].T + m[:3, 3], atol=1e-9)


def test_a_hips_turn_rotates_hips_bound_vertices_about_the_hips(tmp_path):
    char = G.read_gltf(chain_character(tmp_path / "chain.glb"))
    turn = next(c for c in char.clips if c.name == "Turn")
    body = char.pieces[0]
    posed = G.posed_points(char, turn, 1.0)[0]
    arm = _trs(*REST["Armature"])
    pivot = (arm @ np.r_[REST["Hips"][0], 1.0])[:3]
    axis = arm[:3, :3] @ np.array([0.0, 0.0, 1.0])  # the hips' local z in the world
    r = _rodrigues(axis, 90)
    only_hips = (body.weights[:, 0] == 1.0) & (body.joints[:, 0] == 0)
    assert only_hips.sum() >= 6
    expected = (body.points[only_hips] - pivot) @ r.T + pivot
    np.testing.assert_allclose(posed[only_hips], expected, atol=1e-6)
    # every vertex turns with the whole chain (the hips are its root): distances to the pivot kept
    np.testing.assert_allclose(np.linalg.norm(posed - pivot, axis=1),
                               np.linalg.norm(body.points - pivot, axis=1), atol=1e-6)


def test_gltf_with_data_uri_and_normalised_weights_read_like_the_glb(tmp_path):
    a = G.read_gltf(chain_character(tmp_path / "a.glb"))
    b = G.read_gltf(chain_character(tmp_path / "b.gltf", binary=False))
    c = G.read_gltf(chain_character(tmp_path / "c.glb", weights_u8=True))
    for clip in range(2):
        pa = G.posed_points(a, a.clips[clip], 0.8)
        pb = G.posed_points(b, b.clips[clip], 0.8)
        pc = G.posed_points(c, c.clips[clip], 0.8)
        for x, y, z in zip(pa, pb, pc):
            np.testing.assert_array_equal(x, y)
            np.testing.assert_allclose(x, z, atol=5e-3)  # weights rounded to 1/255
    assert np.all(c.pieces[0].weights <= 1.0) and np.allclose(c.pieces[0].weights.sum(1), 1.0)


@pytest.mark.parametrize("content,problem", [
    (b"glTF\x02\x00\x00\x00", "truncated GLB header"),
    (b"[1, 2]", "not an object"),
    (json.dumps({"asset": {"version": "1.0"}}).encode(), "not a glTF 2.0 file"),
    (json.dumps({"asset": {"version": "2.0"}, "nodes": [{"name": "a"}]}).encode(), "no mesh"),
    (b"\x00\xff garbage", "neither GLB nor glTF JSON"),
])
def test_bad_files_are_one_value_error_naming_the_file(tmp_path, content, problem):
    f = tmp_path / "bad.glb"
    f.write_bytes(content)
    with pytest.raises(ValueError) as err:
        G.read_gltf(f)
    assert str(err.value).startswith(f"{f}: ") and problem in str(err.value) and "\n" not in str(err.value)


def test_points_mode_is_refused(tmp_path):
    f = chain_character(tmp_path / "chain.gltf", binary=False)
    doc = json.loads(f.read_text())
    doc["meshes"][1]["primitives"][0]["mode"] = 0
    f.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="mode 0 .only triangles"):
        G.read_gltf(f)
