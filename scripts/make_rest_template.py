"""Write the rest template of the shipped model: its joint points on an Anny body in the training rest.

The template (``hmc_usd/model/weights/rest_template.json``) is the canonical rest that
:meth:`hmc_usd.methods.hmc.HMCMethod` re-poses a character into when its rest differs
(``rest_align``): the part tree's joint points, in the normalised frame (unit height),
predicted by the shipped model on the source body of ``sample_stages/walk_to_tall.usda``
(an Anny body in the A-pose every training character has).

    python scripts/make_rest_template.py
"""

from __future__ import annotations

import json
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    import torch

    from hmc_usd.methods.hmc import HMCMethod
    from hmc_usd.usd.read_source import read_source
    from hmc_usd.usd.stage import open_stage

    src = read_source(open_stage(str(REPO / "sample_stages" / "walk_to_tall.usda")), frames="1:2")
    m = HMCMethod(rest_align=False)
    _, _, _, levels = m._prepare(src.rest_vertices, src.faces)
    with torch.no_grad():
        enc = m.model.encode(levels)
    joints = torch.stack([j for j in enc.joints if j is not None]).mean(0)[0]
    out = {"what": "joint points of the part tree on an Anny body in the training A-pose rest (normalised frame)",
           "character": "sample_stages/walk_to_tall.usda /World/Walker",
           "model_sha256": m.meta.get("sha256", ""),
           "part_parents": [int(p) for p in m.model.config.part_parents],
           "joints": [[round(float(x), 6) for x in row] for row in joints]}
    path = REPO / "hmc_usd" / "model" / "weights" / "rest_template.json"
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
