"""Output paths: checked once, up front, before any work (``retarget``, ``coarsen``, ``batch``)."""

from __future__ import annotations


def check_output_path(path, overwrite: bool, what: str = "output") -> None:
    """Refuse an output path before any work: bad suffix, existing file, missing or read-only directory.

    The directory's permission bits are checked besides ``os.access``, which is
    always true for root: a read-only folder (shared data) stays untouched.
    """
    import os
    import stat
    from pathlib import Path

    from ..errors import BadInputError

    path = Path(path)
    if path.suffix.lower() not in (".usdc", ".usda", ".usd"):
        raise BadInputError(f"{path}: {what} must end in .usdc, .usda or .usd")
    if path.is_dir():
        raise BadInputError(f"{path}: {what} is a directory")
    if path.exists() and not overwrite:
        raise BadInputError(f"{path}: {what} exists; pass --overwrite to replace it")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise BadInputError(f"{path}: {what} directory {parent} does not exist")
    if not os.access(parent, os.W_OK) or not parent.stat().st_mode & (stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH):
        raise BadInputError(f"{path}: {what} directory {parent} is not writable")


def default_sibling(path, tag: str):
    """``<stem>.<tag><suffix>`` next to ``path`` (``out.usdc`` → ``out.rig.usdc``): the default
    name of the rig layer and of the rig shot layer."""
    from pathlib import Path

    path = Path(path)
    return path.with_name(f"{path.stem}.{tag}{path.suffix}")
