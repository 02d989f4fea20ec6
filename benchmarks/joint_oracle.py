"""What the FK translations need from the joint points: ``hmc`` with the rig's true joints swapped in.

    python benchmarks/joint_oracle.py [--set remesh] [--seed 0] [--variants model,true,...] [--write [--notes FILE]]

The cases of a variant set (``rest-pose``, ``rigid``, ``remesh``) are drawn in memory exactly as
``hmc-usd data export-testset --set SET --seed SEED`` draws them
(:func:`hmc_usd.data.variant_sets.variant_cases`): the same characters, clips and frames, and the
same ground truth (each target posed by its own skinning with the source's joint rotations, root
travel scaled by the hip height).  Each case's ret. is run through the shipped ``hmc`` method with
the joint points of its two encodings (every level's, and the root height that scales the root
travel) replaced:

* ``model`` — as shipped (the PMD ``hmc-usd eval`` reports on the exported set);
* ``true`` — both characters' rig joint heads (the bind pose's, in the method's normalised frame);
* ``true-root`` — only the root joint (Hips) and the root height;
* ``true-legs`` — the root and both legs (hip joint, upper leg, knee, ankle, toes);
* ``true-hips`` / ``true-knees`` / ``true-feet`` — parts of the legs (the hip joints and upper legs /
  the knees / the ankles and toes), the root as the model has it;
* ``true-spine`` / ``true-arms`` — the spine, neck and head / both arms and hands;
* ``true-source`` / ``true-target`` — every joint, on one side only;
* ``noise-S`` — the true joints plus Gaussian noise of S ×10⁻² of the height per coordinate
  (a fixed generator per case and side);
* ``bias`` — the model's joints minus their mean error over ``--calibration`` training-split
  characters (per joint and level, in units of the height).

Everything else — skinning, rotations, decoders, detail transfer, the part-rig pieces — is the
shipped method's.  Cases whose rest the method re-poses (arms-forward rests of ``rest-pose``)
are skipped: their encoded joints are not the bind pose's.  PMD ×10⁻² of the target's height,
per case and the mean, and the mean after removing each case's constant offset (the mean of
prediction − ground truth over frames and vertices).  ``--write`` replaces BENCHMARKS.md's
"## Joint points" section, with ``--notes FILE`` (markdown) under its table.
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from hmc_usd.data import splits  # noqa: E402
from hmc_usd.data.characters import DEFAULT_TARGET_VERTICES, character_dir, load_character  # noqa: E402
from hmc_usd.data.rest_poses import posed_vertices  # noqa: E402
from hmc_usd.data.variant_sets import variant_cases  # noqa: E402
from hmc_usd.eval.metrics import mesh_height, pmd  # noqa: E402
from hmc_usd.eval.report import replace_section  # noqa: E402
from hmc_usd.methods.hmc import HMCMethod  # noqa: E402

DEFAULT_VARIANTS = ("model", "true", "true-root", "true-legs", "true-hips", "true-knees", "true-feet", "true-spine",
                    "true-arms", "true-source", "true-target", "noise-0.3", "noise-0.6", "bias")
#: Joint groups of the shared rig (part j is rig joint j; CMU names, hmc_usd.data.poses).
GROUPS = {
    "root": ("Hips",),
    "legs": ("Hips", "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase",
             "RHipJoint", "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase"),
    "hips": ("LHipJoint", "LeftUpLeg", "RHipJoint", "RightUpLeg"),
    "knees": ("LeftLeg", "RightLeg"),
    "feet": ("LeftFoot", "LeftToeBase", "RightFoot", "RightToeBase"),
    "spine": ("LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head"),
    "arms": ("LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LThumb", "LeftFingerBase", "LeftHandFinger1",
             "RightShoulder", "RightArm", "RightForeArm", "RightHand", "RThumb", "RightFingerBase",
             "RightHandFinger1"),
}


def true_joints(ch, norm, count: int) -> np.ndarray:
    """(count, 3) the rig's bind joint heads in the method's normalised frame (unit height)."""
    return norm.apply(np.asarray(ch.bind_world, np.float64)[:count, :3, 3])


class JointSwap(HMCMethod):
    """The shipped ``hmc`` method whose encodings' joint points a callback replaces.

    ``swap(side, digest, enc, norm, case) -> (list of (J, 3) per level, or None to keep them)``;
    ``side`` is "source" or "target", ``case`` the :attr:`case` being retargeted.  The cached
    setups stay as the base class built them; each call hands back a copy of the encoding with
    the new joints and root height.
    """

    swap = None
    case = 0  #: the case being retargeted (seeds the ``noise-S`` variants)

    def _patched(self, setup, rest, faces, side):
        enc, norm = setup[-2], setup[0]
        new = self.swap(side, self._digest(rest, faces), enc, norm, self.case) if self.swap else None
        if new is None:
            return setup
        root = self.model._root()
        joints = [None if j is None else torch.as_tensor(q, dtype=j.dtype)[None] for j, q in zip(enc.joints, new)]
        # the root height is the coarsest joint points' root above the floor (HMC.encode): move it
        # by as much as the root joint moved
        old, top = ([j for j in js if j is not None][-1][:, root, 1] for js in (enc.joints, joints))
        enc = copy.copy(enc)
        enc.joints = joints
        enc.root_height = (enc.root_height + (top - old)).clamp_min(1e-3)
        return setup[:-2] + (enc, setup[-1])

    def _source_setup(self, rest, faces, build=None):
        return self._patched(super()._source_setup(rest, faces, build), rest, faces, "source")

    def _target_setup(self, rest, faces, build=None):
        return self._patched(super()._target_setup(rest, faces, build), rest, faces, "target")


def calibration_bias(method: HMCMethod, count: int, cache_dir) -> list:
    """Per level, the mean (J, 3) error of the model's joint points on ``count`` training characters
    (those the method does not re-pose: a re-posed rest's joints are not the bind pose's)."""
    names = splits.characters("train")
    names = names[:: max(1, -(-len(names) // max(count, 1)))][:count]  # every n-th, spread over the split
    cdir = character_dir(cache_dir, DEFAULT_TARGET_VERTICES)
    errs = []
    for n in names:
        ch = load_character(cdir / f"{n}.npz")
        setup = method._target_setup(ch.vertices.astype(np.float64), ch.faces)
        norm, enc = setup[0], setup[-2]
        if setup[-1] is not None:
            continue
        errs.append([None if j is None else j[0].double().numpy() - true_joints(ch, norm, j.shape[1])
                     for j in enc.joints])
    method.__dict__.get("_setup_cache", {}).clear()
    return [None if e is None else np.mean(np.stack(e), 0) for e in zip(*errs)]


def make_swap(variant: str, chars: dict, names: list, bias=None):
    """The ``JointSwap.swap`` callback of a variant (``chars``: digest → character; ``names``: the rig's joints)."""
    if variant == "model":
        return None
    idx = {n: i for i, n in enumerate(names)}

    def swap(side, digest, enc, norm, case):
        ch = chars[digest]
        out = []
        for k, j in enumerate(enc.joints):
            if j is None:
                out.append(None)
                continue
            pred = j[0].double().numpy()
            true = true_joints(ch, norm, len(pred))
            if variant == "true" or variant == f"true-{side}":
                q = true
            elif variant in ("true-source", "true-target"):
                q = pred
            elif variant.startswith("true-"):
                sel = [idx[n] for n in GROUPS[variant[5:]]]
                q = pred.copy()
                q[sel] = true[sel]
            elif variant.startswith("noise-"):
                g = np.random.default_rng([case, 0 if side == "source" else 1, k])
                q = true + float(variant[6:]) / 100.0 * g.standard_normal(true.shape)
            elif variant == "bias":
                q = pred - bias[k]
            else:
                raise ValueError(f"unknown variant {variant!r}")
            out.append(q)
        return out

    return swap


def run(set_name: str, seed: int, variants, calibration: int, cache_dir, progress=print) -> dict:
    """{variant: (per-case PMD ×10⁻² list, per-case PMD after the constant offset list)}, case labels."""
    method = JointSwap()
    # first: it empties the setup cache, which the cases' setups below then fill for their runs
    bias = calibration_bias(method, calibration, cache_dir) if "bias" in variants else None
    cases, labels, chars = [], [], {}
    for c in variant_cases(set_name, seed=seed, cache_dir=cache_dir):
        src, tgt = c.source, c.target
        s_rest, t_rest = src.vertices.astype(np.float64), tgt.vertices.astype(np.float64)
        heads = method._heads(s_rest, src.faces) or method._heads(t_rest, tgt.faces)  # the pair's, as retarget
        if (method._source_setup(s_rest, src.faces, heads)[-1] is not None
                or method._target_setup(t_rest, tgt.faces, heads)[-1] is not None):
            progress(f"case {c.index:02d}: a rest the method re-poses; skipped")
            continue
        chars[method._digest(s_rest, src.faces)] = src
        chars[method._digest(t_rest, tgt.faces)] = tgt
        gt = posed_vertices(tgt, c.delta, c.root)
        cases.append((c, s_rest, t_rest, posed_vertices(src, c.delta, c.root), gt))
        labels.append(f"{c.index:02d} {src.name}→{tgt.name}")
    names = list(cases[0][0].source.joint_names) if cases else []
    out = {}
    for v in variants:
        method.swap = make_swap(v, chars, names, bias)
        per, flat = [], []
        for c, s_rest, t_rest, s_frames, gt in cases:
            method.case = c.index
            p = method.retarget(s_rest, c.source.faces, s_frames, t_rest, c.target.faces).points
            h = mesh_height(t_rest)
            per.append(100 * pmd(p, gt, height=h))
            flat.append(100 * pmd(p - (p - gt).mean(axis=(0, 1), keepdims=True), gt, height=h))
        out[v] = (per, flat)
        progress(f"{v:>12}: " + " ".join(f"{x:.2f}" for x in per) + f"  mean {np.mean(per):.2f}"
                 f"  (constant offset removed {np.mean(flat):.2f})")
    return out, labels


def _stamp() -> str:
    """Today's date, the commit (``+`` when the tree has changes) and the CPU, for the section's header."""
    import datetime
    import platform
    import subprocess

    def git(*a):
        return subprocess.run(["git", "-C", str(REPO), *a], capture_output=True, text=True).stdout.strip()

    commit = git("rev-parse", "--short", "HEAD") or "unknown"
    dirty = "+" if git("status", "--porcelain", "--untracked-files=no") else ""
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")),
               platform.processor()) if Path("/proc/cpuinfo").exists() else platform.processor()
    return f"{datetime.date.today().isoformat()}, commit {commit}{dirty}, {cpu}"


def table(results: dict, labels: list) -> list:
    head = "| joint points | " + " | ".join(lab.split(" ")[0] for lab in labels) + " | mean | mean, offset removed |"
    lines = [head, "|---|" + "---:|" * (len(labels) + 2)]
    for v, (per, flat) in results.items():
        lines.append(f"| {v} | " + " | ".join(f"{x:.2f}" for x in per) + f" | {np.mean(per):.2f} | {np.mean(flat):.2f} |")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--set", dest="set_name", default="remesh", choices=("rest-pose", "rigid", "remesh"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--variants", default=",".join(DEFAULT_VARIANTS))
    ap.add_argument("--calibration", type=int, default=86, help="training characters for the 'bias' variant")
    ap.add_argument("--cache-dir", type=Path, default=REPO / ".cache" / "hmc_data")
    ap.add_argument("--write", action="store_true", help="replace BENCHMARKS.md's '## Joint points' section")
    ap.add_argument("--notes", type=Path, default=None,
                    help="a markdown file appended under the table (what the figures say: "
                         "benchmarks/joint_points_notes.md for the remesh set)")
    args = ap.parse_args(argv)
    variants = [v for v in args.variants.split(",") if v]
    results, labels = run(args.set_name, args.seed, variants, args.calibration, args.cache_dir)
    cmd = f"python benchmarks/joint_oracle.py --set {args.set_name} --seed {args.seed}"
    if args.notes:
        cmd += f" --notes {args.notes}"
    lines = ["## Joint points", "", f"`{cmd}` ({_stamp()}) — ret. PMD ×10⁻² per case of the set (" +
             ", ".join(labels) + "); the joint points of both encodings replaced as the script's docstring says.",
             "", *table(results, labels), ""]
    text = "\n".join(lines) + ("\n" + args.notes.read_text() if args.notes else "")
    print(text)
    if args.write:
        replace_section(REPO / "BENCHMARKS.md", "Joint points", text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
