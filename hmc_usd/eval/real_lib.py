"""The real-character library (``DATA/real_lib``): its train / validation split, and its characters as USD.

The library holds artist-made rigged glTF characters (``../shared/data/real_lib/README.md`` gives each
one's source and licence).  Characters that share a rig or a mesh are one **family**, and a family
is never split: a validation character's skeleton and mesh are unseen in training.  The split is by
character (never by clip):

* validation humanoids: the Cesium pair (the library's only A-posed characters, CesiumMan and
  RiggedFigure: one hierarchy), the KayKit chibi family (four characters on one rig, props parented
  to the hand bones) and Kenney's blocky human;
* validation non-humanoids: the Mesh2Motion fox-rig family (fox, cat, dog, horse, panda), the snake,
  the spiders and the four-legged skeleton;
* everything else trains.

:func:`import_library` writes every character and its unrigged copy as USD (``hmc-usd import``)
into a cache folder, re-imported when the file or the importer changes.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

#: family → (members, humanoid, split)
FAMILIES = {
    "cesium": (("CesiumMan", "RiggedFigure"), True, "val"),
    "kaykit": (("KayKit_Barbarian", "KayKit_Mage", "KayKit_Rogue", "KayKit_Rogue_Hooded"), True, "val"),
    "kenney": (("Kenney_human",), True, "val"),
    "m2m_human": (("M2M_Human_Male", "M2M_Human_Female", "M2M_Bunny"), True, "train"),
    "quaternius_2017": (("Quaternius_Animated_Human", "Quaternius_Animated_Woman"), True, "train"),
    "quaternius_2019": (("Quaternius_Female_Casual", "Quaternius_Female_Dress", "Quaternius_Male_Casual",
                         "Quaternius_Male_Suit", "Quaternius_Knight", "Quaternius_Cowboy", "Quaternius_Goblin"),
                        True, "train"),
    "quaternius_fruit": (("Quaternius_Avocado", "Quaternius_Banana", "Quaternius_Peach", "Quaternius_Pineapple"),
                         True, "train"),
    "m2m_fox": (("M2M_Fox", "M2M_Cat_Carrot", "M2M_Dog", "M2M_Horse", "M2M_Panda"), False, "val"),
    "m2m_snake": (("M2M_Snake",), False, "val"),
    "spiders": (("M2M_Spider", "Luanti_devtest_spider"), False, "val"),
    "quaternius_skeleton": (("Quaternius_Skeleton",), False, "val"),
    "m2m_kaiju": (("M2M_Kaiju", "M2M_T_Rex"), False, "train"),
    "m2m_fish": (("M2M_Shark", "M2M_Whale"), False, "train"),
    "m2m_birds": (("M2M_Bald_Eagle", "M2M_Dragon"), False, "train"),
    "quaternius_dinosaurs": (("Quaternius_Apatosaurus", "Quaternius_Parasaurolophus", "Quaternius_Stegosaurus",
                              "Quaternius_Triceratops", "Quaternius_Velociraptor"), False, "train"),
    "quaternius_farm": (("Quaternius_Cow", "Quaternius_Horse", "Quaternius_Llama", "Quaternius_Pig",
                         "Quaternius_Pug", "Quaternius_Sheep", "Quaternius_Zebra"), False, "train"),
    "quaternius_pets": (("Quaternius_Cat", "Quaternius_Dog", "Quaternius_Rat", "Quaternius_Frog"), False, "train"),
    "quaternius_fish": (("Quaternius_Dolphin", "Quaternius_Fish1", "Quaternius_Manta_ray", "Quaternius_Piranha",
                         "Quaternius_Shark"), False, "train"),
    "quaternius_flyers": (("Quaternius_Bat", "Quaternius_Bird", "Quaternius_Chick", "Quaternius_Dragon",
                           "Quaternius_Eagle", "Quaternius_Wasp"), False, "train"),
}


@dataclass(frozen=True)
class LibraryCharacter:
    name: str
    file: Path
    family: str
    humanoid: bool
    split: str  # "train" | "val"


def _table() -> dict:
    out = {}
    for fam, (members, humanoid, split) in FAMILIES.items():
        for m in members:
            out[m] = (fam, humanoid, split)
    return out


def library(data_root) -> list:
    """The library's characters present under ``data_root/real_lib``, in file-name order.

    A file the table does not list is left out (it has no family, so no split); so is a listed
    character whose file is missing.
    """
    lib = Path(data_root) / "real_lib"
    if not lib.is_dir():
        return []
    table = _table()
    out = []
    for f in sorted(lib.iterdir()):
        if f.suffix in (".glb", ".gltf") and f.stem in table:
            fam, humanoid, split = table[f.stem]
            out.append(LibraryCharacter(f.stem, f, fam, humanoid, split))
    return out


def split(data_root, which: str, humanoid: bool | None = None) -> list:
    """The characters of one split (``"train"`` / ``"val"``), optionally humanoids (or not) alone."""
    return [c for c in library(data_root) if c.split == which and (humanoid is None or c.humanoid == humanoid)]


def default_cache() -> Path:
    """Where imported library characters are kept: ``<repo>/.cache/real_lib``, beside the test sets."""
    return Path(__file__).resolve().parents[2] / ".cache" / "real_lib"


def _key(path: Path) -> str:
    from ..usd import from_gltf

    h = hashlib.sha256(path.read_bytes())
    h.update(Path(from_gltf.__file__).read_bytes())  # re-imported when the importer changes
    h.update(Path(from_gltf.G.__file__).read_bytes())
    return h.hexdigest()[:16]


def import_library(data_root, cache, names=None) -> dict:
    """Import the library's characters (or ``names``) into ``cache``; returns ``{name: (rigged, target)}``.

    Files are ``cache/<name>.usdc`` (the UsdSkel character at ``/World/<name>``) and
    ``cache/<name>_target.usdc`` (unrigged, ``/World/<name>_Target``); a ``.key`` file beside them
    records what they were made from, and they are remade when it differs.
    """
    from ..usd.from_gltf import write_import

    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    out = {}
    for c in library(data_root):
        if names is not None and c.name not in names:
            continue
        rigged, target, keyf = cache / f"{c.name}.usdc", cache / f"{c.name}_target.usdc", cache / f"{c.name}.key"
        key = _key(c.file)
        if not (rigged.is_file() and target.is_file() and keyf.is_file() and keyf.read_text() == key):
            write_import(c.file, rigged, target, overwrite=True, name=c.name)
            keyf.write_text(key)
        out[c.name] = (rigged, target)
    return out


def split_table() -> str:
    """The split as a markdown table (docs, BENCHMARKS)."""
    rows = ["| family | characters | humanoid | split |", "|---|---|---|---|"]
    for fam, (members, humanoid, split) in FAMILIES.items():
        rows.append(f"| {fam} | {', '.join(members)} | {'y' if humanoid else 'n'} | {split} |")
    return "\n".join(rows)


if __name__ == "__main__":  # pragma: no cover - a listing for people
    print(json.dumps({k: v[2] for k, v in _table().items()}, indent=1))
