"""Regenerate schemas/generatedSchema.usda and schemas/plugInfo.json (development time only).

Usage: ``python scripts/regen_schema.py [OUT_DIR]`` (needs jinja2, from the ``dev``
extra); OUT_DIR defaults to ``schemas/`` (tests regenerate into a temporary
directory and compare with the committed files).

Runs ``python -m pxr.Usd.usdGenSchema schemas/schema.usda schemas/`` and then
replaces the ``@PLUG_INFO_*@`` placeholders that usdGenSchema leaves in a
codeless (resource-only) plugInfo.json, so the directory can be passed to
``Plug.Registry().RegisterPlugins`` as is.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCHEMAS = Path(__file__).resolve().parents[1] / "schemas"

# A resource plugin: paths are relative to the directory of plugInfo.json; no library.
_PLACEHOLDERS = {
    "@PLUG_INFO_ROOT@": ".",
    "@PLUG_INFO_RESOURCE_PATH@": ".",
    "@PLUG_INFO_LIBRARY_PATH@": "",
}


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    out = Path(args[0]) if args else SCHEMAS
    subprocess.run(
        [sys.executable, "-m", "pxr.Usd.usdGenSchema", str(SCHEMAS / "schema.usda"), str(out)],
        check=True,
        stdout=subprocess.DEVNULL,
    )
    plug_info = out / "plugInfo.json"
    text = plug_info.read_text()
    for key, value in _PLACEHOLDERS.items():
        text = text.replace(key, value)
    # plugInfo.json allows '#' comments; strip them to check it is valid JSON now.
    body = "\n".join(line for line in text.splitlines() if not line.lstrip().startswith("#"))
    info = json.loads(body)
    for plugin in info["Plugins"]:
        for type_name, type_info in plugin["Info"]["Types"].items():
            alias = type_info.get("alias", {}).get("UsdSchemaBase")
            # USD refuses a Types key equal to its alias (the schema would not register).
            if alias == type_name:
                raise SystemExit(f"{plug_info}: Types key {type_name!r} equals its alias")
    plug_info.write_text(text)
    print(f"wrote {plug_info} and {out / 'generatedSchema.usda'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
