"""Registration of the codeless ``HmcPartSkinningAPI`` schema shipped in ``schemas/``."""

from __future__ import annotations

import logging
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
    from pxr import Plug, Usd

    Plug.Registry().RegisterPlugins(plugin_dir())
    _registered = True
    if Usd.SchemaRegistry().FindAppliedAPIPrimDefinition(PART_SKINNING_API) is None:
        # USD builds its schema registry once, at the first stage opened (or schema looked up); a
        # plugin registered after that is not seen in this process.  The layers hmc-usd writes are
        # unaffected (apiSchemas is authored directly); HasAPI / the schema's properties are.
        logging.getLogger(__name__).warning(
            "%s is not registered with USD: a stage was opened before `import hmc_usd`; import it first, "
            "or set PXR_PLUGINPATH_NAME=%s", PART_SKINNING_API, plugin_dir())
