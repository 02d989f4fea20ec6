"""`hmc-usd preview` and :mod:`hmc_usd.render`: pictures of real geometry, error colouring, bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from pxr import Sdf, Usd, UsdGeom, Vt

import hmc_usd.render as render
from hmc_usd.cli.main import main
from hmc_usd.usd.read_source import read_source
from usd_fixtures import bake_reference, make_point_cache_stage, make_skinned_stage, make_target_stage, prism_mesh

SIZE = 64  # panel height used by the CLI tests (small: CPU is scarce)


def run(args, capsys):
    rc = main([str(a) for a in args])
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    """A skinned source, an unrigged target, retargeted (nn-transfer) into a shot."""
    d = tmp_path_factory.mktemp("preview")
    src = make_skinned_stage(d / "src.usda", n_frames=6, start=1.0)
    tgt = make_target_stage(d / "tgt.usda", "prism")
    layer = Sdf.Layer.CreateNew(str(d / "input.usda"))
    layer.subLayerPaths = ["tgt.usda", "src.usda"]
    src_layer = Sdf.Layer.FindOrOpen(src)
    for key in ("startTimeCode", "endTimeCode", "timeCodesPerSecond", "upAxis", "metersPerUnit"):
        layer.pseudoRoot.SetInfo(key, src_layer.pseudoRoot.GetInfo(key))
    layer.Save()
    rc = main(["retarget", str(d / "input.usda"), "-t", "/World/Target", "-o", str(d / "res.usdc"),
               "--shot", str(d / "shot.usda"), "--method", "nn-transfer", "--quiet"])
    assert rc == 0
    return d


@pytest.fixture
def captured(monkeypatch):
    """Record the arguments the CLI passes to contact_sheet (and still draw)."""
    calls = []
    real = render.contact_sheet

    def spy(rows, output, frame_labels=None, views=("front", "side"), errors=None, **kw):
        calls.append({"rows": rows, "labels": frame_labels, "views": views, "errors": errors})
        return real(rows, output, frame_labels, views, errors, **kw)

    monkeypatch.setattr(render, "contact_sheet", spy)
    return calls


def _image(path) -> np.ndarray:
    return np.asarray(Image.open(path).convert("RGB"))


# --------------------------------------------------------------------------- CLI


def test_png_grows_by_one_panel_line_per_row_and_view(shot, tmp_path, capsys):
    two, one = tmp_path / "two.png", tmp_path / "one.png"
    rc, out, err = run(["preview", shot / "shot.usda", "-o", two, "--size", SIZE, "--count", 3], capsys)
    assert rc == 0, err
    assert "2 rows × 3 frames × 2 views" in out
    rc, _, err = run(["preview", shot / "shot.usda", "-o", one, "--size", SIZE, "--count", 3, "--views", "front"],
                     capsys)
    assert rc == 0, err
    h2, h1 = Image.open(two).size[1], Image.open(one).size[1]
    assert h2 - h1 == 2 * SIZE  # source + result, one more view
    assert sorted(p.name for p in tmp_path.iterdir()) == ["one.png", "two.png"]  # no temporaries left


def test_gif_has_one_picture_per_frame(shot, tmp_path, capsys, captured):
    out = tmp_path / "anim.gif"
    rc, _, err = run(["preview", shot / "shot.usda", "-o", out, "--size", SIZE, "--frames", "1,3,6"], capsys)
    assert rc == 0, err
    img = Image.open(out)
    assert img.format == "GIF" and img.n_frames == 3
    assert captured[0]["labels"] == ["t = 1", "t = 3", "t = 6"]
    # --frames A:B spreads --count frames, A:B:step takes every step
    rc, _, err = run(["preview", shot / "shot.usda", "-o", tmp_path / "b.gif", "--size", SIZE, "--frames", "2:6:2"],
                     capsys)
    assert rc == 0, err
    assert Image.open(tmp_path / "b.gif").n_frames == 3


def test_skinned_source_is_drawn_posed_and_result_as_composed(shot, tmp_path, capsys, captured):
    rc, _, err = run(["preview", shot / "shot.usda", "-o", tmp_path / "p.png", "--size", SIZE, "--count", 6], capsys)
    assert rc == 0, err
    (call,) = captured
    (s_title, s_frames, _), (r_title, r_frames, _) = call["rows"]
    assert s_title == "source Char" and r_title == "result Target"
    times = np.arange(1.0, 7.0)
    stage = Usd.Stage.Open(str(shot / "shot.usda"))
    # Source: UsdSkel's own bake (independent of the project's reader), posed, not the rest mesh.
    baked = bake_reference(stage, "/World/Parent/Char", times)
    np.testing.assert_allclose(s_frames, baked, atol=1e-5)
    rest = read_source(stage, "/World/Parent/Char", frames=(1, 1)).rest_vertices
    assert np.abs(s_frames - rest[None]).max() > 0.05
    # Result: the composed time-sampled points of the target mesh, world space.
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Target/Body"))
    for i, t in enumerate(times):
        l2w = np.array(mesh.ComputeLocalToWorldTransform(t)).T
        p = np.asarray(mesh.GetPointsAttr().Get(t), np.float64)
        np.testing.assert_allclose(r_frames[i], p @ l2w[:3, :3].T + l2w[:3, 3], atol=1e-6)
    assert np.abs(r_frames[-1] - r_frames[0]).max() > 0.01  # it moves


def test_plain_input_draws_the_source_and_a_named_static_target(shot, tmp_path, capsys, captured):
    rc, _, err = run(["preview", shot / "input.usda", "-o", tmp_path / "a.png", "--size", SIZE, "--count", 2], capsys)
    assert rc == 0, err
    assert [r[0] for r in captured[0]["rows"]] == ["source Char"]  # no provenance, no point cache
    rc, _, err = run(["preview", shot / "input.usda", "-o", tmp_path / "b.png", "--size", SIZE, "--count", 2,
                      "-t", "/World/Target"], capsys)
    assert rc == 0, err
    title, frames, _ = captured[1]["rows"][1]
    assert title == "target Target (rest)" and np.array_equal(frames[0], frames[1])
    # a point cache alone is the source; its frames are the time-sampled points
    cache = make_point_cache_stage(tmp_path / "cache.usda", n_frames=4, start=1.0)
    rc, _, err = run(["preview", cache, "-o", tmp_path / "c.gif", "--size", SIZE], capsys)
    assert rc == 0, err
    (title, frames, _), = captured[2]["rows"]
    assert title == "source Mesh0" and len(frames) == 4 and np.abs(frames[1] - frames[0]).max() > 1e-3


def test_a_result_layer_alone_is_drawn_over_the_input_it_records(shot, tmp_path, capsys, captured):
    rc, _, err = run(["preview", shot / "shot.usda", "-o", tmp_path / "shot.png", "--size", SIZE, "--count", 3],
                     capsys)
    assert rc == 0, err
    rc, _, err = run(["preview", shot / "res.usdc", "-o", tmp_path / "res.png", "--size", SIZE, "--count", 3],
                     capsys)
    assert rc == 0, err  # was: "target is not a mesh (typeless prim)"
    via_shot, alone = captured
    assert [r[0] for r in alone["rows"]] == ["source Char", "result Target"]
    for (_, a, _), (_, b, _) in zip(via_shot["rows"], alone["rows"]):
        np.testing.assert_allclose(a, b)
    # moved away from its input: one line saying where the input should be and what to do
    moved = tmp_path / "moved.usdc"
    moved.write_bytes((shot / "res.usdc").read_bytes())
    rc, _, err = run(["preview", moved, "-o", tmp_path / "m.png", "--size", SIZE, "--count", 3], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert f"{moved}: a result layer" in err and str(tmp_path / "input.usda") in err and "--shot" in err, err
    assert not (tmp_path / "m.png").exists()


def test_quiet_help_names_only_what_preview_has(capsys):
    assert main(["preview", "--help"]) == 0
    text = capsys.readouterr().out
    assert "--json" not in text  # -q's shared help mentioned a --json preview lacks
    assert "-q, --quiet" in text and "--scale [row|shared]" in text


@pytest.mark.real
def test_real_character_source_matches_the_reader(shared_data, tmp_path, capsys, captured):
    stage_path = shared_data / "stages" / "cesium_to_riggedfigure.usda"
    if not stage_path.is_file():
        pytest.skip(f"{stage_path} not found")
    rc, _, err = run(["preview", stage_path, "-o", tmp_path / "c.png", "--size", SIZE, "--frames", "1,30",
                      "-t", "/World/RiggedFigure_Target"], capsys)
    assert rc == 0, err
    src = captured[0]["rows"][0][1]
    stage = Usd.Stage.Open(str(stage_path))
    for i, t in enumerate((1.0, 30.0)):
        want = read_source(stage, "/World/CesiumMan", frames=(t, t)).frames[0]
        np.testing.assert_allclose(src[i], want, atol=1e-9)
    assert np.abs(src[1] - src[0]).max() > 0.05  # it walks


def _perturbed_shot(d: Path, out: Path, offset: float) -> Path:
    """A layer over ``shot.usda`` moving the target's points by ``offset`` (m) along X at every frame."""
    layer = Sdf.Layer.CreateNew(str(out))
    layer.subLayerPaths = [str(d / "shot.usda")]
    stage = Usd.Stage.Open(str(d / "shot.usda"))
    for key in ("startTimeCode", "endTimeCode", "timeCodesPerSecond", "upAxis", "metersPerUnit"):
        layer.pseudoRoot.SetInfo(key, stage.GetRootLayer().pseudoRoot.GetInfo(key))
    attr = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Target/Body")).GetPointsAttr()
    spec = Sdf.CreatePrimInLayer(layer, "/World/Target/Body")
    a = Sdf.AttributeSpec(spec, "points", Sdf.ValueTypeNames.Point3fArray)
    for t in attr.GetTimeSamples():
        p = np.asarray(attr.Get(t), np.float32).copy()
        p[p[:, 1] > 0.5, 0] += offset  # the upper half only: errors vary over the mesh
        layer.SetTimeSample(a.path, t, Vt.Vec3fArray.FromNumpy(p))
    layer.Save()
    return out


def test_error_colouring_follows_the_result(shot, tmp_path, capsys, captured):
    gt = f"{shot / 'shot.usda'}:/World/Target"
    same, moved = tmp_path / "same.png", tmp_path / "moved.png"
    rc, out_same, err = run(["preview", shot / "shot.usda", "-o", same, "--size", SIZE, "--count", 2,
                             "--ground-truth", gt], capsys)
    assert rc == 0, err
    bad = _perturbed_shot(shot, tmp_path / "moved.usda", 0.05)
    rc, out_moved, err = run(["preview", bad, "-o", moved, "--size", SIZE, "--count", 2, "--ground-truth", gt],
                             capsys)
    assert rc == 0, err
    e_same, e_moved = captured[0]["errors"][1], captured[1]["errors"][1]
    assert len(captured[1]["rows"]) == 3 and captured[1]["rows"][2][0] == "ground truth Target"
    assert np.abs(e_same).max() < 1e-4
    # 5 cm on a 1 m tall target = 5 ×10⁻² of the height, on the upper half only
    np.testing.assert_allclose(e_moved.max(), 5.0, rtol=1e-3)
    assert 0.0 < e_moved.min() + 1e-6 and e_moved.min() < 1e-4
    assert "mean error 0.00" in out_same and "mean error 0.00" not in out_moved
    a, b = _image(same), _image(moved)
    assert a.shape != b.shape or np.abs(a.astype(int) - b).max() > 50  # colours (and colour-bar ticks) change


@pytest.mark.parametrize(
    "args, needle",
    [
        (["missing.usda", "-o", "{d}/x.png"], "missing.usda: file not found"),
        (["{shot}", "-o", "{d}/x.jpg"], "x.jpg: output must end in .png"),
        (["{shot}", "-o", "{d}/no/x.png"], "does not exist"),
        (["{shot}", "-o", "{d}/x.png", "--target", "/World/Nope"], ":/World/Nope: prim not found"),
        (["{shot}", "-o", "{d}/x.png", "--frames", "50:60"], "outside the stage/animation range"),
        (["{shot}", "-o", "{d}/x.png", "--frames", "1,b"], "--frames must be"),
        (["{shot}", "-o", "{d}/x.png", "--views", "back"], "--views must list"),
        (["{shot}", "-o", "{d}/x.png", "--ground-truth", "{src}:/World/Parent/Char"], "vertices, target /World/Target"),
        (["{shot}", "-o", "{d}/x.png", "--ground-truth", "{d}/nogt.usda"], "nogt.usda: file not found"),
        (["{shot}", "-o", "{d}/x.png", "--count", "0"], "--count"),
    ],
)
def test_bad_input_is_one_line_exit_2_nothing_written(shot, tmp_path, capsys, args, needle):
    subst = {"shot": shot / "shot.usda", "src": shot / "src.usda", "d": tmp_path}
    rc, out, err = run(["preview"] + [a.format(**subst) for a in args], capsys)
    assert rc == 2, err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert needle in err and (len(lines) == 1 or "Usage" in err), err
    assert list(tmp_path.iterdir()) == []


def test_existing_output_needs_overwrite(shot, tmp_path, capsys):
    out = tmp_path / "x.png"
    out.write_bytes(b"keep")
    rc, _, err = run(["preview", shot / "shot.usda", "-o", out, "--size", SIZE, "--count", 1], capsys)
    assert rc == 2 and "exists; pass --overwrite" in err
    assert out.read_bytes() == b"keep"
    rc, _, err = run(["preview", shot / "shot.usda", "-o", out, "--size", SIZE, "--count", 1, "--overwrite"], capsys)
    assert rc == 0, err
    assert Image.open(out).format == "PNG"


# --------------------------------------------------------------------------- renderer


def _prism_rows(t_count=3):
    pts, counts, indices = prism_mesh(8, 6, radius=0.15, height=1.0)
    from hmc_usd.usd.read_source import triangulate

    faces, _ = triangulate(counts, indices)
    frames = np.stack([pts + [0.3 * t, 0, 0] for t in range(t_count)])
    return [("a", frames, faces), ("b", frames * [1, 0.6, 1], faces)]


def test_contact_sheet_png_and_gif(tmp_path):
    rows = _prism_rows(4)
    png = render.contact_sheet(rows, tmp_path / "s.png", panel_height=50)
    gif = render.contact_sheet(rows, tmp_path / "s.gif", panel_height=50, views=("front",))
    assert Image.open(png).format == "PNG"
    assert Image.open(gif).n_frames == 4
    # error colouring adds a colour bar: wider, and coloured pixels appear
    err = [None, np.linspace(0, 1, rows[1][1].size // 3).reshape(rows[1][1].shape[:2])]
    coloured = render.contact_sheet(rows, tmp_path / "e.png", panel_height=50, errors=err)
    plain, tinted = _image(png), _image(coloured)
    assert tinted.shape[1] > plain.shape[1]
    sat = lambda im: (im.max(-1).astype(int) - im.min(-1)).max()  # noqa: E731
    assert sat(tinted) > sat(plain) + 40


def test_each_row_has_its_own_scale_unless_shared():
    rows = [(t, np.asarray(f, float), fa) for t, f, fa in _prism_rows(2)]  # b is 0.6 times as tall as a
    win = render._windows(rows, "front")
    heights = win[..., 3] - win[..., 2]
    np.testing.assert_allclose(heights[1] / heights[0], 0.6)  # each row's range is its own mesh's
    assert np.allclose(heights, heights[:, :1])  # shared by the row's frames
    shared = render._windows(rows, "front", shared=True)
    widths, heights = shared[..., 1] - shared[..., 0], shared[..., 3] - shared[..., 2]
    assert np.allclose(widths, widths.flat[0]) and np.allclose(heights, heights.flat[0])
    # each panel is centred on its own mesh (the rows travel along X)
    for w in (win, shared):
        np.testing.assert_allclose((w[0, :, 0] + w[0, :, 1]) / 2, [0.0, 0.3], atol=1e-9)


def _box(height):
    """A 0.4 m wide, 0.3 m deep box ``height`` metres tall standing on y = 0: (frames (1, 8, 3), faces)."""
    x, z = 0.2, 0.15
    v = np.array([[sx * x, y, sz * z] for y in (0.0, height) for sx in (-1, 1) for sz in (-1, 1)], float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    return v[None], faces


def _clay_extents(img, label_w=0):
    """Vertical pixel extent of each band of clay-coloured (red > blue) pixels, top to bottom."""
    clay = (img[:, label_w:, 0].astype(int) - img[:, label_w:, 2] > 12).any(axis=1)
    runs, start = [], None
    for i, on in enumerate(np.r_[clay, False]):
        if on and start is None:
            start = i
        elif not on and start is not None:
            runs.append(i - start)
            start = None
    return runs


def test_a_short_character_next_to_a_tall_one_fills_its_own_row(tmp_path):
    short, tall = _box(1.8), _box(4.5)
    out = render.contact_sheet([("short", *short), ("tall", *tall)], tmp_path / "s.png", views=("front",),
                               panel_height=80)
    heights = _clay_extents(_image(out))
    assert len(heights) == 2 and min(heights) >= 0.85 * 80, heights  # before: the short one ~40 % of the tall
    shared = render.contact_sheet([("short", *short), ("tall", *tall)], tmp_path / "t.png", views=("front",),
                                  panel_height=80, scale="shared")
    h_short, h_tall = _clay_extents(_image(shared))
    assert abs(h_short / h_tall - 1.8 / 4.5) < 0.05


def test_preview_scale_option_reaches_the_renderer(shot, tmp_path, capsys, monkeypatch):
    seen = []
    real = render.contact_sheet
    monkeypatch.setattr(render, "contact_sheet", lambda *a, **kw: seen.append(kw["scale"]) or real(*a, **kw))
    for scale in ("row", "shared"):
        rc, _, err = run(["preview", shot / "shot.usda", "-o", tmp_path / f"{scale}.png", "--size", SIZE, "--count",
                          1, "--scale", scale], capsys)
        assert rc == 0, err
    assert seen == ["row", "shared"]


def test_row_titles_are_drawn_whole_inside_the_picture(tmp_path):
    frames, faces = _box(1.8)
    name = "result RiggedFigure_Target"  # one long word: was cut by the figure's left edge ("iggedFigure_Target")
    out = render.contact_sheet([(name, frames, faces)], tmp_path / "s.png", views=("front",))  # 200 px panels
    img = _image(out).astype(int)
    dark = img.max(axis=2) < 120
    assert dark[:, :40].any()  # the title's ink is there, in the strip on the left
    assert not dark[:, :3].any()  # and starts inside the picture
    fs = render.fs_of(200)
    assert render.fit_text("RiggedFigure_Target", fs, render.MAX_LABEL_WIDTH) == "RiggedFigure_Target"
    cut = render.fit_text("RiggedFigure_Target", fs, 60)
    assert cut.startswith("Rigg") and cut.endswith("…") and render.text_width(cut, fs) <= 60


def test_rasterize_depth_order_and_coverage():
    # two overlapping squares (two triangles each); the nearer (depth 1) must win where they overlap
    quad = np.array([[0, 1, 2], [0, 2, 3]])
    far = np.array([[2, 2], [14, 2], [14, 14], [2, 14]], float)
    near = far + 4
    pix = np.concatenate([far[quad], near[quad]])
    depth = np.concatenate([np.zeros((2, 3)), np.ones((2, 3))])
    colors = np.array([[1, 0, 0], [1, 0, 0], [0, 0, 1], [0, 0, 1]], float)
    img = render.rasterize(pix, depth, colors, 20, 20)
    assert tuple(img[10, 10]) == (0, 0, 1)  # overlap: near (blue)
    assert tuple(img[4, 4]) == (1, 0, 0)  # far only
    assert tuple(img[0, 0]) == (1, 1, 1)  # background
    assert (img == [0, 0, 1]).all(-1).sum() == 12 * 12  # the near square covers its 12×12 pixel centres


def test_contact_sheet_refuses_bad_arrays(tmp_path):
    rows = _prism_rows(2)
    with pytest.raises(ValueError, match="frames"):
        render.contact_sheet([("a", rows[0][1][0, :, :2], rows[0][2])], tmp_path / "x.png")
    with pytest.raises(ValueError, match="row 1 has 1 frames"):
        render.contact_sheet([rows[0], ("b", rows[1][1][:1], rows[1][2])], tmp_path / "x.png")
    with pytest.raises(ValueError, match="errors of row 0"):
        render.contact_sheet(rows, tmp_path / "x.png", errors=[np.zeros(3), None])
    with pytest.raises(ValueError, match=".png or .gif"):
        render.contact_sheet(rows, tmp_path / "x.jpg")
    with pytest.raises(ValueError, match="view"):
        render.contact_sheet(rows, tmp_path / "x.png", views=("back",))
    assert list(tmp_path.iterdir()) == []


def test_data_preview_draws_through_the_renderer():
    from matplotlib.figure import Figure

    from hmc_usd.data.preview import draw_mesh

    _, frames, faces = _prism_rows(1)[0]
    fig = Figure()
    ax = fig.add_subplot()
    draw_mesh(ax, frames[0], faces, pieces=np.arange(len(frames[0])) % 3, view="side", title="x")
    (im,) = ax.get_images()
    arr = im.get_array()
    assert arr.shape[2] == 3 and (arr < 0.99).any()
    assert len(np.unique(arr.reshape(-1, 3)[(arr < 0.99).any(-1).ravel()].round(1), axis=0)) > 3  # pieces tinted
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig).draw()  # it draws


def test_row_titles_give_each_views_panel_height(tmp_path, monkeypatch):
    """A 1 m box travelling 3 m in depth: its front panel is titled 1 m tall, its top panel (depth up the
    screen) about 4 m; the titles say "panel", not the character's height."""
    import trimesh

    box = trimesh.creation.box((1.0, 1.0, 1.0))
    v = np.asarray(box.vertices, dtype=np.float64)
    frames = np.stack([v + [0.0, 0.5, z] for z in (0.0, 1.5, 3.0)])
    seen = []
    real = render.fit_text
    monkeypatch.setattr(render, "fit_text", lambda text, *a, **k: seen.append(text) or real(text, *a, **k))
    render.contact_sheet([("box", frames, np.asarray(box.faces))], tmp_path / "box.png", views=("front", "top"),
                         panel_height=80)
    titles = [t for t in seen if t.startswith("box")]
    front = next(t for t in titles if t.endswith("front"))
    top = next(t for t in titles if t.endswith("top"))
    assert "panel\u00a01\u00a0m" in front, front
    assert "panel\u00a04\u00a0m" in top, top
