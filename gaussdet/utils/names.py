"""File names for free text (queries, sentences, labels).

``query_filename`` is the one rule every writer and every evaluator uses, so a mask
written for a query is found again by the evaluator. A text that is already a safe
file name is used as it is; any text that had to be changed (a path separator or a
character illegal on common file systems replaced, cut because it is too long *in
bytes*, a name the file system reserves) gets a short hash of the original text, so
two different texts never share a file.
"""

from __future__ import annotations

import hashlib
import re

_UNSAFE = re.compile(r"[/\\\x00-\x1f:*?\"<>|]")
# Names Windows reserves (with or without an extension); "." and ".." everywhere.
_RESERVED = {"con", "prn", "aux", "nul", *(f"com{i}" for i in range(10)), *(f"lpt{i}" for i in range(10))}
# File systems limit a name to 255 bytes; atomic writes add a prefix and a suffix.
MAX_STEM_BYTES = 120


def _cut_utf8(text: str, max_bytes: int) -> str:
    """The longest prefix of ``text`` whose UTF-8 encoding fits in ``max_bytes``."""
    return text.encode("utf-8")[:max_bytes].decode("utf-8", errors="ignore")


def query_filename(query: str, max_bytes: int = MAX_STEM_BYTES) -> str:
    """The file stem used for a query or sentence: ``PRED/<frame>/<stem>.png``."""
    text = query.strip()
    stem = _UNSAFE.sub("_", text).rstrip(". ")
    reserved = stem in ("", ".", "..") or stem.split(".")[0].lower() in _RESERVED
    if stem == text and not reserved and len(stem.encode("utf-8")) <= max_bytes:
        return stem
    h = hashlib.sha1(query.encode("utf-8")).hexdigest()[:8]
    if reserved:
        return f"_{stem.strip('.')}-{h}" if stem.strip(".") else f"_-{h}"
    return f"{_cut_utf8(stem, max_bytes - 9)}-{h}"
