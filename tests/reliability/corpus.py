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
