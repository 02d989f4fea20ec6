"""Fixed train / val / test splits by character seed and by motion clip.

These definitions are the contract every reported number depends on: do not
change them; add a new version instead.

Characters (``{kind}_{seed:04d}``, kind ``human`` or ``stylized``): seeds
``0 … N_CHARACTERS[kind] − 1``; ``seed % 10`` in 0–7 → train, 8 → val,
9 → test (128 / 16 / 16 per kind).

Clips: the explicit lists below (ids as :func:`hmc_usd.data.poses.clip_ids`
spells them); every clip not named in VAL or TEST is train.
"""

from __future__ import annotations

from .characters import KINDS, character_name

SPLITS = ("train", "val", "test")
VERSION = 1
N_CHARACTERS = {"human": 160, "stylized": 160}

TEST_CLIPS = (
    "cmu_classic/12_03",
    "cmu_iclone/001_14",
    "cmu_iclone/002_02",  # walk
    "cmu_iclone/002_07",  # swordplay
    "cmu_iclone/005_05",  # dance, leg raised above the hip
    "cmu_iclone/005_16",  # dance
)
VAL_CLIPS = (
    "cmu_classic/03_03",
    "cmu_iclone/002_04",  # jump, balance
    "cmu_iclone/003_02",  # walk on uneven terrain
    "cmu_iclone/005_11",  # dance, sideways steps
)


def _check(split: str) -> None:
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")


def seed_split(seed: int) -> str:
    r = int(seed) % 10
    return "train" if r < 8 else ("val" if r == 8 else "test")


def characters(split: str, kinds=KINDS) -> list:
    """Character names of ``split`` (sorted by kind, then seed)."""
    _check(split)
    kinds = (kinds,) if isinstance(kinds, str) else tuple(kinds)
    return [character_name(k, s) for k in kinds for s in range(N_CHARACTERS[k]) if seed_split(s) == split]


def clip_split(clip_id: str) -> str:
    if clip_id in TEST_CLIPS:
        return "test"
    if clip_id in VAL_CLIPS:
        return "val"
    return "train"


def clips(split: str, available=None) -> list:
    """Clip ids of ``split`` among ``available`` (default: every clip on disk)."""
    from .poses import clip_ids

    _check(split)
    available = clip_ids() if available is None else list(available)
    return [c for c in available if clip_split(c) == split]


def split_summary(cache_dir=None, target_vertices: int | None = None) -> dict:
    """Per split: character counts (defined / cached), phenotype ranges of the cached ones,
    clips and frames of the pose bank (when built)."""
    import numpy as np

    from .characters import DEFAULT_TARGET_VERTICES, character_dir, load_character
    from .poses import load_pose_bank, pose_bank_path

    cdir = character_dir(cache_dir, target_vertices or DEFAULT_TARGET_VERTICES)
    bank = None
    if pose_bank_path(cache_dir).is_file():
        bank = load_pose_bank(pose_bank_path(cache_dir), build=False)
    out = {"version": VERSION, "cache": str(cdir)}
    for split in SPLITS:
        entry = {}
        for kind in KINDS:
            names = characters(split, kind)
            present = [n for n in names if (cdir / f"{n}.npz").is_file()]
            e = {"defined": len(names), "cached": len(present)}
            if present:
                chars = [load_character(cdir / f"{n}.npz") for n in present]
                ph = {k: [c.meta["phenotype"][k] for c in chars] for k in chars[0].meta["phenotype"]}
                e["phenotype_range"] = {k: [round(min(v), 3), round(max(v), 3)] for k, v in ph.items()}
                e["children"] = int(sum(a < 0.5 for a in ph["age"]))
                e["height_m"] = [round(min(c.height for c in chars), 3), round(max(c.height for c in chars), 3)]
                e["vertices"] = [int(min(len(c.vertices) for c in chars)), int(max(len(c.vertices) for c in chars))]
                e["multi_piece_accessories"] = int(sum(c.n_pieces > 1 for c in chars))
            entry[kind] = e
        if bank is not None:
            cl = clips(split, bank.clips)
            entry["clips"] = cl
            entry["frames"] = int(sum(bank.info[c]["frames"] for c in cl))
        out[split] = entry
    return out
