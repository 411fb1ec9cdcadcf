"""The check every table with a ``kind`` and keys of its own shares (``[topology]``,
``[flow]``): a known kind, and only the keys that kind takes."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

__all__ = ["check_kind"]


def check_kind(section: Mapping[str, Any], kinds: Mapping[str, Iterable[str]], what: str,
               error: type[Exception], kinds_text: str | None = None,
               keys_text: str | None = None) -> str:
    """The section's ``kind``, after refusing an unknown kind or a key it does not take.

    Parameters
    ----------
    section : mapping
        The table, with its ``kind``.
    kinds : mapping
        Every kind and the keys it takes (besides ``kind``).
    what : str
        What the table is (``"topology"``, ``"flow"``), for the messages.
    error : exception type
        What to raise (a ``ValueError`` subclass: ``ConfigError``, ``TopologyError``).
    kinds_text, keys_text : str, optional
        How to list the accepted kinds and the kind's keys (default: their names).

    Raises
    ------
    error
        ``unknown <what> kind 'x'; accepted kinds are ...`` or ``<what> kind 'x' does not
        take key(s) [...]; accepted: ...``.
    """
    kind = section.get("kind")
    if not isinstance(kind, str) or kind not in kinds:
        listing = kinds_text if kinds_text is not None else str(list(kinds))
        raise error(f"unknown {what} kind {kind!r}; accepted kinds are {listing}")
    accepted = list(kinds[kind])
    unknown = sorted(set(section) - set(accepted) - {"kind"})
    if unknown:
        listing = keys_text if keys_text is not None else str(["kind", *accepted])
        raise error(f"{what} kind {kind!r} does not take key(s) {unknown}; accepted: {listing}")
    return str(kind)
