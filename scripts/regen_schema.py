"""Regenerate schemas/generatedSchema.usda and schemas/plugInfo.json (development time only).

Usage: ``python scripts/regen_schema.py`` (needs jinja2, from the ``dev`` extra).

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


def main() -> int:
    subprocess.run(
        [sys.executable, "-m", "pxr.Usd.usdGenSchema", str(SCHEMAS / "schema.usda"), str(SCHEMAS)],
        check=True,
    )
    plug_info = SCHEMAS / "plugInfo.json"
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
    print(f"wrote {plug_info} and {SCHEMAS / 'generatedSchema.usda'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
