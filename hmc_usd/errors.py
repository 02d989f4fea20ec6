"""Exceptions shared by every layer of hmc-usd.

The CLI maps them to exit codes: :class:`BadInputError` → 2 (the user's
input is wrong), any other :class:`HmcError` → 1 (we failed).  Messages are
one line and name the file, the prim and the problem, e.g.
``shot.usda:/World/Char: target has no Mesh prims``.

Who raises what:

* numeric code (``geometry/``, ``model/``) raises ``ValueError`` / ``TypeError``
  as numpy and trimesh do: it knows neither files nor prims;
* the boundary — ``usd/`` (readers, writers), ``methods/`` (their options),
  ``api`` and the CLI — raises :class:`BadInputError` for what the user gave,
  and turns a numeric ``ValueError`` raised on the user's data into one naming
  the file and prim (:func:`user_data`; a ``TypeError`` stays a bug of ours).
  ``model/checkpoint.py`` reads the file ``--weights`` names, so it is a boundary too.
"""

from __future__ import annotations

import contextlib


class HmcError(Exception):
    """A failure of hmc-usd itself (exit code 1)."""

    exit_code = 1


class BadInputError(HmcError):
    """The input (file, prim, option, data) is unusable (exit code 2)."""

    exit_code = 2


def where(path: str | None = None, prim: str | None = None) -> str:
    """Format the ``file:prim`` prefix used by every error message."""
    parts = [p for p in (str(path) if path else None, str(prim) if prim else None) if p]
    return ":".join(parts)


def bad_input(problem: str, path: str | None = None, prim: str | None = None) -> BadInputError:
    """Build a :class:`BadInputError` whose message starts with ``file:prim:``."""
    loc = where(path, prim)
    return BadInputError(f"{loc}: {problem}" if loc else problem)


@contextlib.contextmanager
def user_data(path: str | None = None, prim: str | None = None):
    """Numeric code run on the user's data: its ``ValueError`` becomes a
    :class:`BadInputError` whose message starts with ``file:prim:`` (exit code 2).

    An :class:`HmcError` passes through unchanged.
    """
    try:
        yield
    except HmcError:
        raise
    except ValueError as exc:  # a TypeError is a bug of ours (a wrong type passed inward), not bad input
        text = " ".join(str(exc).split()) or type(exc).__name__
        raise bad_input(text, path, prim) from exc
