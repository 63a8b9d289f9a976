"""RFC 9110 byte ranges (section 14), the part a single-representation server needs: pure.

:func:`select_range` reads ``Range`` (and ``If-Range``) against a representation of
``length`` bytes with entity tag ``etag`` and says what to answer:

- ``None``: the whole representation, 200 (no ``Range``; one this server ignores, as RFC
  9110 14.2 lets it: another unit than ``bytes``, a syntax error, several ranges; or an
  ``If-Range`` that does not match the current strong entity tag, a date included);
- ``(first, last)``: the inclusive byte positions to send, 206 with ``Content-Range:
  bytes first-last/length``;
- :class:`Unsatisfiable`: 416 with ``Content-Range: bytes */length`` (every range starts
  at or past the end; a suffix range of 0; any range of an empty representation).

Multiple ranges would need ``multipart/byteranges``; the clients here (a resumed or split
segment download) ask for one, so several are answered whole.
"""

from __future__ import annotations

import re

_SPEC = re.compile(r"^\s*(\d*)\s*-\s*(\d*)\s*$")


class Unsatisfiable(Exception):
    """No range of the request overlaps the representation (answer 416)."""


def _if_range_holds(if_range: str | None, etag: str) -> bool:
    if if_range is None:
        return True
    value = if_range.strip()
    return not value.startswith("W/") and value == etag  # strong comparison; dates: no


def select_range(
    range_header: str | None, length: int, etag: str, if_range: str | None = None
) -> tuple[int, int] | None:
    """The byte range to answer, ``None`` for the whole representation.

    Parameters
    ----------
    range_header : str or None
        The request's ``Range`` field.
    length : int
        The representation's length in bytes.
    etag : str
        Its strong entity tag, quoted (``"..."``).
    if_range : str or None
        The request's ``If-Range`` field.

    Raises
    ------
    Unsatisfiable
        The range cannot be satisfied (416).
    """
    if range_header is None or not _if_range_holds(if_range, etag):
        return None
    unit, sep, specs = range_header.partition("=")
    if not sep or unit.strip().lower() != "bytes":
        return None
    parts = specs.split(",")
    if len(parts) != 1:
        return None
    m = _SPEC.match(parts[0])
    if m is None or (not m.group(1) and not m.group(2)):
        return None
    first_text, last_text = m.group(1), m.group(2)
    if not first_text:  # a suffix: the last N bytes
        n = int(last_text)
        if n == 0 or length == 0:
            raise Unsatisfiable
        return max(0, length - n), length - 1
    first = int(first_text)
    last = int(last_text) if last_text else length - 1
    if last_text and last < first:
        return None  # invalid: ignored
    if first >= length:
        raise Unsatisfiable
    return first, min(last, length - 1)
