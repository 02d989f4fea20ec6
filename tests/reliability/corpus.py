"""The bad-input corpus: small hostile inputs built in a temporary folder.

Each case is a function ``build(d: Path) -> Case`` registered with :func:`case`;
it writes its inputs under ``d`` and says how ``hmc-usd`` must refuse them: the
exit code and what the one stderr line must name (the file, the prim, the
problem).  Nothing here is committed data: every input is generated.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

CASES: dict = {}


@dataclass
class Case:
    argv: list                      # CLI arguments; "{out}" is replaced by the -o path
    expect: list                    # substrings of the one error line (file, prim, problem)
    code: int = 2
    out: str = "out.hmc.usdc"       # the -o path, relative to the case folder
    setup: object = None            # optional callable run just before (e.g. chmod)
    teardown: object = None
    env: dict = field(default_factory=dict)


def case(name):
    def register(fn):
        CASES[name] = fn
        return fn
    return register


# --------------------------------------------------------------------------- builders


def shot(d: Path, *layers, name="shot.usda") -> str:
    """A root layer sublayering ``layers`` (strongest first), with the last one's time metadata."""
    from pxr import Sdf

    layer = Sdf.Layer.CreateNew(str(d / name))
    layer.subLayerPaths = [Path(p).name for p in layers]
    src = Sdf.Layer.FindOrOpen(str(layers[-1]))
    for key in ("startTimeCode", "endTimeCode", "timeCodesPerSecond", "upAxis", "metersPerUnit"):
        if src.pseudoRoot.HasInfo(key):
            layer.pseudoRoot.SetInfo(key, src.pseudoRoot.GetInfo(key))
    layer.Save()
    return str(d / name)


def good(d: Path, target_kind="prism", **src_kw):
    """(shot path, source path, target path): a skinned source and an unrigged target."""
    from usd_fixtures import make_skinned_stage, make_target_stage

    src = make_skinned_stage(d / "src.usda", n_frames=src_kw.pop("n_frames", 4), **src_kw)
    tgt = make_target_stage(d / "tgt.usda", target_kind)
    return shot(d, tgt, src), src, tgt


def edit(path, fn):
    """Open ``path`` as a stage, apply ``fn(stage)`` and save its root layer."""
    from pxr import Usd

    stage = Usd.Stage.Open(str(path))
    fn(stage)
    stage.GetRootLayer().Save()
    return str(path)


def retarget(stage, *extra, target="/World/Target", method="rest-pose"):
    args = ["retarget", str(stage), "-t", target, "-o", "{out}", "-q"]
    if method:
        args += ["-m", method]
    return args + [str(a) for a in extra]


def set_points(stage, prim, fn, time=None):
    from pxr import Usd, UsdGeom, Vt

    attr = UsdGeom.Mesh(stage.GetPrimAtPath(prim)).GetPointsAttr()
    t = Usd.TimeCode.Default() if time is None else time
    p = np.asarray(attr.Get(t), dtype=np.float64).copy()
    p = fn(p)
    attr.Set(Vt.Vec3fArray.FromNumpy(np.asarray(p, dtype=np.float32)), t)


TGT = "/World/Target/Body"


def dense_target(stage):
    """Edit for :func:`edit`: the target mesh becomes a 40,000-vertex prism (200 sides × 200 rings)."""
    from pxr import UsdGeom, Vt
    from usd_fixtures import prism_mesh

    pts, counts, indices = prism_mesh(200, 200)
    m = UsdGeom.Mesh(stage.GetPrimAtPath(TGT))
    m.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)))
    m.GetFaceVertexCountsAttr().Set(Vt.IntArray(counts.tolist()))
    m.GetFaceVertexIndicesAttr().Set(Vt.IntArray(indices.tolist()))
SKEL = "/World/Parent/Char/Skel"
ANIM = "/World/Parent/Char/Skel/Anim"
BODY = "/World/Parent/Char/Geom/Body"


# --------------------------------------------------------------------------- silently wrong results


def _dup_joint(attr_prim, attr_name):
    def build(d):
        from pxr import Vt

        s, src, _ = good(d)

        def fn(stage):
            attr = stage.GetPrimAtPath(attr_prim).GetAttribute(attr_name)
            joints = list(attr.Get())
            joints[-1] = joints[0]
            attr.Set(Vt.TokenArray(joints))
        edit(src, fn)
        return Case(retarget(s), ["shot.usda", attr_prim, "duplicate joint path", "'J0'"])
    return build


case("duplicate_joint_skeleton")(_dup_joint(SKEL, "joints"))
case("duplicate_joint_animation")(_dup_joint(ANIM, "joints"))


@case("duplicate_joint_mesh_order")
def _(d):
    from pxr import Vt
    from usd_fixtures import make_skinned_stage, make_target_stage

    src = make_skinned_stage(d / "src.usda", n_frames=4, mesh_joint_order=True)
    s = shot(d, make_target_stage(d / "tgt.usda"), src)
    edit(src, lambda st: st.GetPrimAtPath(BODY).GetAttribute("skel:joints").Set(Vt.TokenArray(["J0", "J0/J1", "J0"])))
    return Case(retarget(s), ["shot.usda", BODY, "duplicate joint path 'J0'"])


@case("absurd_target_vertex")
def _(d):
    s, _, tgt = good(d)
    edit(tgt, lambda st: set_points(st, TGT, lambda p: (p.__setitem__((3, 0), 3.4e38), p)[1]))
    return Case(retarget(s), ["shot.usda", TGT, "absurdly far", "vertex 3"])


@case("absurd_target_vertex_1e7")
def _(d):
    s, _, tgt = good(d)
    edit(tgt, lambda st: set_points(st, TGT, lambda p: (p.__setitem__((5, 1), 1e7), p)[1]))
    return Case(retarget(s), ["shot.usda", TGT, "absurdly far"])


@case("inf_target_vertex")
def _(d):
    s, _, tgt = good(d)
    edit(tgt, lambda st: set_points(st, TGT, lambda p: (p.__setitem__((0, 2), np.inf), p)[1]))
    return Case(retarget(s), ["shot.usda", TGT, "NaN or inf"])


@case("absurd_source_rest")
def _(d):
    s, src, _ = good(d)
    edit(src, lambda st: set_points(st, BODY, lambda p: (p.__setitem__((2, 0), 1e30), p)[1]))
    return Case(retarget(s), ["shot.usda", BODY, "absurdly far"])


@case("absurd_point_cache_frame")
def _(d):
    from usd_fixtures import make_point_cache_stage, make_target_stage

    src = make_point_cache_stage(d / "src.usda", n_frames=4)
    edit(src, lambda st: set_points(st, "/World/Cache/Mesh0", lambda p: (p.__setitem__((1, 1), 2e36), p)[1], 2.0))
    s = shot(d, make_target_stage(d / "tgt.usda"), src)
    return Case(retarget(s), ["shot.usda", "/World/Cache/Mesh0", "posed points", "absurdly far"])


def _missing(kind):
    def build(d):
        from pxr import Sdf

        s, src, tgt = good(d)
        layer = Sdf.Layer.FindOrOpen(s)
        if kind == "sublayer":
            layer.subLayerPaths.insert(0, "gone.usda")
            expect = ["shot.usda", "sublayer @gone.usda@", "--allow-missing-layers"]
        else:
            spec = Sdf.CreatePrimInLayer(layer, "/World/Extra")
            spec.specifier = Sdf.SpecifierDef
            arc = Sdf.Reference("gone.usda") if kind == "reference" else Sdf.Payload("gone.usda")
            (spec.referenceList if kind == "reference" else spec.payloadList).Prepend(arc)
            expect = ["shot.usda", "@gone.usda@", kind, "/World/Extra"]
        layer.Save()
        return Case(retarget(s), expect)
    return build


for _kind in ("sublayer", "reference", "payload"):
    case(f"missing_{_kind}")(_missing(_kind))


@case("broken_sublayer")
def _(d):
    s, src, tgt = good(d)
    (d / "broken.usda").write_text('#usda 1.0\ndef Xform "A" {\n  double x = \n}\n')
    from pxr import Sdf

    layer = Sdf.Layer.FindOrOpen(s)
    layer.subLayerPaths.insert(0, "broken.usda")
    layer.Save()
    return Case(retarget(s), ["shot.usda", "broken.usda", "--allow-missing-layers"])


# --------------------------------------------------------------------------- checkpoints


def tiny_checkpoint(path, meta_name="tiny"):
    """A small HMC checkpoint written by save_checkpoint (what ``hmc-usd train`` writes)."""
    import torch

    from hmc_usd.model.checkpoint import save_checkpoint
    from hmc_usd.model.hmc import HMC, HMCConfig

    torch.manual_seed(0)
    model = HMC(HMCConfig(levels=0, parts=6, code_dim=16, widths=(16, 16, 16), hidden=32, decoder_hidden=32,
                          part_embed=4))
    save_checkpoint(path, model, meta={"working_vertices": 300, "ratio": 0.6, "eps": 0.01, "name": meta_name})
    return str(path)


def _resave(path, fn, redigest=True):
    """Load the raw payload, change it with ``fn(payload)``, save it back (digest recomputed)."""
    import torch

    from hmc_usd.model.checkpoint import content_digest

    payload = torch.load(path, weights_only=True)
    fn(payload)
    if redigest and isinstance(payload.get("config"), dict) and isinstance(payload.get("state_dict"), dict):
        payload["content_sha256"] = content_digest(payload["config"], payload["state_dict"])
    torch.save(payload, path)


def flip_tensor_bit(path):
    """Flip one bit inside the largest tensor record of a torch zip archive."""
    import zipfile

    with zipfile.ZipFile(path) as zf:
        info = max((i for i in zf.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
    raw = bytearray(Path(path).read_bytes())
    name_len = int.from_bytes(raw[info.header_offset + 26:info.header_offset + 28], "little")
    extra_len = int.from_bytes(raw[info.header_offset + 28:info.header_offset + 30], "little")
    data = info.header_offset + 30 + name_len + extra_len
    raw[data + info.file_size // 2] ^= 0x04
    Path(path).write_bytes(bytes(raw))


def _ckpt_case(change, expect):
    def build(d):
        s, _, _ = good(d)
        ck = tiny_checkpoint(d / "mine.pt")
        change(ck)
        return Case(retarget(s, "--weights", ck, method=None), ["mine.pt", *expect])
    return build


def _first_key(p):
    return sorted(p["state_dict"])[0]


def _set_first(p, value_fn):
    k = _first_key(p)
    p["state_dict"][k] = value_fn(p["state_dict"][k])


CHECKPOINT_CASES = {
    "flipped_bit": (flip_tensor_bit, ["does not match its recorded SHA-256"]),
    "wrong_shape": (lambda ck: _resave(ck, lambda p: _set_first(p, lambda t: t.new_zeros(tuple(t.shape) + (2,)))),
                    ["weights do not fit", "size mismatch"]),
    "missing_key": (lambda ck: _resave(ck, lambda p: p["state_dict"].pop(_first_key(p))), ["missing key"]),
    "unexpected_key": (lambda ck: _resave(ck, lambda p: p["state_dict"].__setitem__("bogus.weight", p["state_dict"][_first_key(p)])),
                       ["unexpected key bogus.weight"]),
    "unknown_config_key": (lambda ck: _resave(ck, lambda p: p["config"].__setitem__("bogus", 1)),
                           ["bad model config", "bogus"]),
    "missing_config": (lambda ck: _resave(ck, lambda p: p.pop("config")), ["no model config"]),
    "config_not_dict": (lambda ck: _resave(ck, lambda p: p.__setitem__("config", [1, 2])), ["malformed model config"]),
    "no_state_dict": (lambda ck: _resave(ck, lambda p: p.pop("state_dict")), ["no state_dict"]),
    "nan_tensor": (lambda ck: _resave(ck, lambda p: _set_first(p, lambda t: t.clone().fill_(float("nan")))),
                   ["contains NaN or inf"]),
    "stale_digest": (lambda ck: _resave(ck, lambda p: _set_first(p, lambda t: t + 1e-3), redigest=False),
                     ["does not match its recorded SHA-256"]),
    "wrong_format": (lambda ck: _resave(ck, lambda p: p.__setitem__("format", "other/9")), ["not an hmc-usd checkpoint"]),
    "truncated": (lambda ck: Path(ck).write_bytes(Path(ck).read_bytes()[:2000]), ["not a loadable hmc-usd checkpoint"]),
    "empty_file": (lambda ck: Path(ck).write_bytes(b""), ["not a loadable hmc-usd checkpoint"]),
    "random_bytes": (lambda ck: Path(ck).write_bytes(np.random.default_rng(0).bytes(4096)),
                     ["not a loadable hmc-usd checkpoint"]),
}

for _name, (_change, _expect) in CHECKPOINT_CASES.items():
    case(f"checkpoint_{_name}")(_ckpt_case(_change, _expect))


class _Evil:
    def __reduce__(self):
        return (print, ("malicious pickle ran",))


@case("checkpoint_malicious_pickle")
def _(d):
    import torch

    s, _, _ = good(d)
    torch.save({"format": "hmc-usd/1", "evil": _Evil()}, d / "mine.pt")
    return Case(retarget(s, "--weights", d / "mine.pt", method=None),
                ["mine.pt", "pickled objects, which are never run"])


# --------------------------------------------------------------------------- messages


def _target_case(points_fn=None, topo=None, xform=None, expect=()):
    def build(d):
        from pxr import UsdGeom, Vt

        s, _, tgt = good(d)

        def fn(stage):
            mesh = UsdGeom.Mesh(stage.GetPrimAtPath(TGT))
            if points_fn:
                set_points(stage, TGT, points_fn)
            if topo:
                counts, indices = topo(np.asarray(mesh.GetFaceVertexCountsAttr().Get()),
                                       np.asarray(mesh.GetFaceVertexIndicesAttr().Get()))
                mesh.GetFaceVertexCountsAttr().Set(Vt.IntArray([int(c) for c in counts]))
                mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray([int(i) for i in indices]))
            if xform is not None:
                UsdGeom.Xformable(mesh.GetPrim()).AddScaleOp().Set(xform)
        edit(tgt, fn)
        return Case(retarget(s), ["shot.usda", *expect])
    return build


def _neg(c, i):
    i = i.copy()
    i[4] = -3
    return c, i


def _oob(c, i):
    i = i.copy()
    i[4] = 999
    return c, i


def _sum_mismatch(c, i):
    c = c.copy()
    c[0] += 1
    return c, i


def _degenerate(c, i):
    return np.full(len(i) // 3 or 1, 3), np.repeat(i[: (len(i) // 3 or 1)], 3)


case("target_zero_extent")(_target_case(lambda p: np.zeros_like(p) + 0.5, expect=["/World/Target:", "zero extent"]))
case("target_degenerate_faces")(_target_case(topo=_degenerate, expect=["/World/Target", "no non-degenerate faces"]))
case("target_negative_face_index")(_target_case(topo=_neg, expect=[TGT, "negative index (-3)"]))
case("target_face_index_out_of_range")(_target_case(topo=_oob, expect=[TGT, "out of range", "max 999"]))
case("target_face_counts_mismatch")(_target_case(topo=_sum_mismatch, expect=[TGT, "invalid mesh topology"]))
case("target_singular_transform")(_target_case(xform=(1.0, 0.0, 1.0), expect=[TGT, "singular"]))


@case("output_paths_must_differ")
def _(d):
    s, _, _ = good(d)
    return Case(retarget(s, "--rig", "--shot", d / "out.hmc.rig.usdc"),
                ["out.hmc.rig.usdc", "shot layer is also the rig layer"])


@case("shot_is_output")
def _(d):
    s, _, _ = good(d)
    return Case(retarget(s, "--shot", d / "out.hmc.usdc"), ["out.hmc.usdc", "shot layer"])


@case("syntax_error")
def _(d):
    (d / "shot.usda").write_text('#usda 1.0\ndef Xform "World" {\n    double x = \n}\n')
    return Case(retarget(d / "shot.usda"), ["shot.usda", "cannot open as USD", "line 3"])


@case("corrupt_crate")
def _(d):
    from pxr import Usd

    stage = Usd.Stage.CreateNew(str(d / "c.usdc"))
    stage.DefinePrim("/World/Target", "Xform")
    stage.GetRootLayer().Save()
    raw = bytearray((d / "c.usdc").read_bytes())
    mid = len(raw) // 2
    raw[mid:mid + 40] = b"\xff" * 40
    (d / "shot.usdc").write_bytes(bytes(raw))
    (d / "c.usdc").unlink()
    return Case(retarget(d / "shot.usdc"), ["shot.usdc", "cannot open as USD: "])


@case("truncated_crate")
def _(d):
    (d / "shot.usdc").write_bytes(b"PXR-USDC" + b"\0" * 20)
    return Case(retarget(d / "shot.usdc"), ["shot.usdc", "cannot open as USD", "too small"])


def _huge_frames(kind):
    def build(d):
        from hmc_usd.usd.memory import BYTES_PER_FRAME_VERTEX, available_memory
        from usd_fixtures import make_skinned_stage, make_target_stage

        have = available_memory() or 2**40
        if kind == "source":
            src = make_skinned_stage(d / "src.usda", n_frames=4, n_sides=60, n_rings=50)  # 3000 vertices
            tgt = make_target_stage(d / "tgt.usda")
            n_vertices, prim = 3000, "/World/Parent/Char"
        else:
            src = make_skinned_stage(d / "src.usda", n_frames=4)
            tgt = make_target_stage(d / "tgt.usda")

            edit(tgt, dense_target)  # a 40k-vertex target, a small source
            n_vertices, prim = 40000, "/World/Target"
        s = shot(d, tgt, src)
        frames = 2 * have // (n_vertices * BYTES_PER_FRAME_VERTEX[kind]) + 1
        if kind == "target":  # the source must fit, the target not
            assert frames * 54 * BYTES_PER_FRAME_VERTEX["source"] < have
        step = 3.0 / frames
        return Case(retarget(s, "--frames", f"1:4:{step:.6g}"), ["shot.usda", prim, "GiB", "--frames"])
    return build


case("frames_exceed_memory_source")(_huge_frames("source"))
case("frames_exceed_memory_target")(_huge_frames("target"))


def _usage(args, expect):
    def build(d):
        s, _, _ = good(d)
        return Case([a.replace("{shot}", s) for a in args], expect)
    return build


for _name, _args, _expect in (
    ("usage_unknown_option", ["retarget", "{shot}", "-t", "/World/Target", "--bogus"], ["--bogus", "retarget --help"]),
    ("usage_missing_target", ["retarget", "{shot}"], ["--target", "retarget --help"]),
    ("usage_top_k_zero", ["retarget", "{shot}", "-t", "/World/Target", "--top-k", "0"], ["--top-k"]),
    ("usage_top_k_text", ["retarget", "{shot}", "-t", "/World/Target", "--top-k", "many"], ["--top-k", "many"]),
    ("usage_unknown_command", ["retargte", "{shot}"], ["retargte", "hmc-usd --help"]),
    ("usage_missing_stage", ["retarget"], ["STAGE"]),
    ("usage_info_extra_arg", ["info", "{shot}", "extra"], ["extra", "info --help"]),
    ("frames_syntax", ["retarget", "{shot}", "-t", "/World/Target", "--frames", "a:b", "-o", "{out}"], ["--frames", "a:b"]),
    ("frames_reversed", ["retarget", "{shot}", "-t", "/World/Target", "--frames", "4:1", "-o", "{out}"], ["before start"]),
    ("frames_zero_step", ["retarget", "{shot}", "-t", "/World/Target", "--frames", "1:4:0", "-o", "{out}"], ["step must be > 0"]),
    ("frames_nan", ["retarget", "{shot}", "-t", "/World/Target", "--frames", "nan:4", "-o", "{out}"], ["--frames"]),
    ("frames_out_of_range", ["retarget", "{shot}", "-t", "/World/Target", "--frames", "500:600", "-o", "{out}",
                             "-m", "rest-pose"], ["shot.usda", "outside the stage/animation range"]),
    ("bad_method", ["retarget", "{shot}", "-t", "/World/Target", "-m", "magic", "-o", "{out}"], ["unknown method 'magic'"]),
    ("weights_with_other_method", ["retarget", "{shot}", "-t", "/World/Target", "-m", "nn-transfer", "--weights",
                                   "x.pt", "-o", "{out}"], ["--weights is for --method hmc"]),
    ("weights_missing_file", ["retarget", "{shot}", "-t", "/World/Target", "--weights", "nope.pt", "-o", "{out}"],
     ["nope.pt", "no such checkpoint file"]),
    ("detail_with_other_method", ["retarget", "{shot}", "-t", "/World/Target", "-m", "rest-pose", "--no-detail",
                                  "-o", "{out}"], ["--detail / --no-detail are for --method hmc"]),
):
    case(_name)(_usage(_args, _expect))


@case("train_unknown_config_key")
def _(d):
    import json

    (d / "cfg.json").write_text(json.dumps({"bogus_key": 1}))
    return Case(["train", "--config", str(d / "cfg.json"), "-o", str(d / "run")],
                ["cfg.json", "bad training config", "bogus_key"])


# --------------------------------------------------------------------------- already handled (kept so)


def _bad_target(kind, expect):
    def build(d):
        from usd_fixtures import make_bad_stage, make_skinned_stage

        src = make_skinned_stage(d / "src.usda", n_frames=4)
        s = shot(d, make_bad_stage(d / "bad.usda", kind), src)
        return Case(retarget(s), ["shot.usda", *expect])
    return build


case("target_missing_prim")(lambda d: Case(retarget(good(d)[0], target="/World/Nope"),
                                           ["shot.usda", "/World/Nope", "target prim not found"]))
case("target_not_mesh")(_bad_target("not_mesh", ["/World/Target", "has no Mesh prims"]))
case("target_empty_mesh")(_bad_target("empty_mesh", [TGT, "empty mesh"]))
case("target_nan_points")(_bad_target("nan_points", [TGT, "NaN or inf"]))


@case("no_animation")
def _(d):
    from usd_fixtures import make_bad_stage, make_target_stage

    s = shot(d, make_target_stage(d / "tgt.usda"), make_bad_stage(d / "src.usda", "no_animation"))
    return Case(retarget(s), ["shot.usda", "no animated source"])


case("stage_missing_file")(lambda d: Case(retarget(d / "missing.usda"), ["missing.usda", "file not found"]))
case("stage_directory")(lambda d: (d.joinpath("dir.usda").mkdir(), Case(retarget(d / "dir.usda"),
                                                                        ["dir.usda", "directory"]))[1])
case("stage_unknown_extension")(lambda d: (d.joinpath("shot.txt").write_text("x"),
                                           Case(retarget(d / "shot.txt"), ["shot.txt", "unknown extension"]))[1])


@case("stage_not_usd_text")
def _(d):
    from usd_fixtures import make_bad_stage

    return Case(retarget(make_bad_stage(d / "junk.usda", "not_usd")), ["junk.usda", "cannot open as USD"])


case("stage_binary_garbage")(lambda d: (d.joinpath("g.usdc").write_bytes(np.random.default_rng(1).bytes(3000)),
                                        Case(retarget(d / "g.usdc"), ["g.usdc", "cannot open as USD"]))[1])
case("output_dir_missing")(lambda d: Case(retarget(good(d)[0]), ["no/dir/o.usdc", "does not exist"],
                                          out="no/dir/o.usdc"))
case("output_bad_suffix")(lambda d: Case(retarget(good(d)[0]), ["o.abc", "must end in .usdc"], out="o.abc"))


@case("output_exists")
def _(d):
    s, _, _ = good(d)
    (d / "out.hmc.usdc").write_bytes(b"keep me")
    c = Case(retarget(s), ["out.hmc.usdc", "exists", "--overwrite"])
    c.out = "never.usdc"  # the existing file must stay as it was (the snapshot checks it)
    c.argv = [a if a != "{out}" else str(d / "out.hmc.usdc") for a in c.argv]
    return c


@case("output_is_input")
def _(d):
    s, _, _ = good(d)
    c = Case(retarget(s, "--overwrite"), ["shot.usda", "input"])
    c.argv = [a if a != "{out}" else s for a in c.argv]
    c.out = "never.usdc"
    return c


@case("output_is_a_sublayer_of_the_input")
def _(d):
    s, src, _ = good(d)
    c = Case(retarget(s, "--overwrite"), ["src.usda", "layer of the input"])
    c.argv = [a if a != "{out}" else src for a in c.argv]
    c.out = "never.usdc"
    return c


@case("output_dir_read_only")
def _(d):
    import os

    s, _, _ = good(d)
    (d / "ro").mkdir()
    return Case(retarget(s), ["ro/o.usdc", "not writable"], out="ro/o.usdc",
                setup=lambda: os.chmod(d / "ro", 0o555), teardown=lambda: os.chmod(d / "ro", 0o755))


case("target_is_source")(lambda d: Case(retarget(good(d)[0], target="/World/Parent/Char"),
                                        ["shot.usda", "/World/Parent/Char", "target is (inside) the source"]))
case("target_holds_source")(lambda d: Case(retarget(good(d)[0], target="/World"),
                                           ["shot.usda:/World", "target holds meshes of the source"]))
case("rig_on_mesh_target")(lambda d: Case(retarget(good(d)[0], "--rig", target=TGT), [TGT, "a rig needs"]))


@case("several_sources")
def _(d):
    from usd_fixtures import make_point_cache_stage, make_skinned_stage, make_target_stage

    s = shot(d, make_target_stage(d / "t.usda"), make_point_cache_stage(d / "b.usda", n_frames=3, start=1.0),
             make_skinned_stage(d / "a.usda", n_frames=3))
    return Case(retarget(s), ["shot.usda", "several animated sources", "--source"])


case("source_prim_missing")(lambda d: Case(retarget(good(d)[0], "--source", "/World/Ghost"),
                                           ["shot.usda", "/World/Ghost", "source prim not found"]))
case("source_inside_skelroot")(lambda d: Case(retarget(good(d)[0], "--source", BODY),
                                              ["shot.usda", BODY, "inside SkelRoot"]))


@case("source_nan_frame")
def _(d):
    from usd_fixtures import make_bad_stage, make_target_stage

    s = shot(d, make_target_stage(d / "tgt.usda"), make_bad_stage(d / "src.usda", "nan_source"))
    return Case(retarget(s), ["shot.usda", "/World/Cache/Mesh0", "NaN or inf"])


@case("source_point_count_changes")
def _(d):
    from usd_fixtures import make_point_cache_stage, make_target_stage

    src = make_point_cache_stage(d / "src.usda", n_frames=4)
    edit(src, lambda st: set_points(st, "/World/Cache/Mesh0", lambda p: p[:-1], 2.0))
    s = shot(d, make_target_stage(d / "tgt.usda"), src)
    return Case(retarget(s), ["shot.usda", "/World/Cache/Mesh0", "point count changes"])


@case("source_empty_mesh")
def _(d):
    s, src, _ = good(d)
    edit(src, lambda st: st.GetPrimAtPath(BODY).GetAttribute("points").Clear())
    return Case(retarget(s), ["shot.usda", BODY, "no points"])


@case("duplicate_joint_rigged_target")
def _(d):
    from pxr import Vt
    from usd_fixtures import make_point_cache_stage, make_skinned_stage

    t = make_skinned_stage(d / "t.usda", n_frames=3)

    def fn(stage):
        attr = stage.GetPrimAtPath(SKEL).GetAttribute("joints")
        joints = list(attr.Get())
        joints[-1] = joints[0]
        attr.Set(Vt.TokenArray(joints))
    edit(t, fn)
    s = shot(d, t, make_point_cache_stage(d / "s.usda", n_frames=4))
    return Case(retarget(s, "--source", "/World/Cache", target="/World/Parent/Char"),
                ["shot.usda", SKEL, "duplicate joint path 'J0'"])
