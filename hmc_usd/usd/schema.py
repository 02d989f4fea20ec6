"""Registration of the codeless ``HmcPartSkinningAPI`` schema shipped in ``schemas/``."""

from __future__ import annotations

from importlib import resources

_registered = False

#: The applied API schema describing ``primvars:hmc:partIndices`` / ``partWeights``.
PART_SKINNING_API = "HmcPartSkinningAPI"


def plugin_dir() -> str:
    """Directory holding the schema's ``plugInfo.json`` (installed as ``hmc_usd.schemas``)."""
    return str(resources.files("hmc_usd.schemas"))


def register() -> None:
    """Register the schema plugin once per process (must precede the first opened stage)."""
    global _registered
    if _registered:
        return
    from pxr import Plug

    Plug.Registry().RegisterPlugins(plugin_dir())
    _registered = True
