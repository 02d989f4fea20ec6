"""Retargeting methods behind one interface (:class:`~hmc_usd.methods.base.Method`).

``get_method(name)`` builds one by its ``--method`` name.  Heavy imports
(torch for ``hmc``) happen only when that method is built.
"""

from __future__ import annotations

from ..errors import BadInputError
from .base import Method

#: name → "module:Class", imported lazily.
METHODS = {
    "hmc": "hmc_usd.methods.hmc:HMCMethod",
    "nn-transfer": "hmc_usd.methods.nn_transfer:NNTransfer",
    "rest-pose": "hmc_usd.methods.rest_pose:RestPose",
}

#: The method used when none is named (the shipped weights, hmc_usd/model/weights).
DEFAULT_METHOD = "hmc"


def get_method(name: str | None = None, **options) -> Method:
    """Instantiate a method by name (``None`` → :data:`DEFAULT_METHOD`)."""
    import importlib

    name = name or DEFAULT_METHOD
    if name not in METHODS:
        raise BadInputError(f"unknown method {name!r}; choose one of {', '.join(sorted(METHODS))}")
    module, cls = METHODS[name].split(":")
    return getattr(importlib.import_module(module), cls)(**options)


__all__ = ["Method", "METHODS", "DEFAULT_METHOD", "get_method"]
