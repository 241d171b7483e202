"""Decode a lab's text file (Motive CSV, pts timecodes) whatever editor or spreadsheet last
saved it: the encodings seen in the wild, never a UnicodeDecodeError."""

from __future__ import annotations


def decode_text(raw: bytes) -> str:
    """UTF-16 when the bytes start with a UTF-16 byte-order mark (a spreadsheet's "Unicode
    text"), else UTF-8 (BOM or not), else latin-1 (old Windows exports), which never fails."""
    if raw[:2] in (b"\xff\xfe", b"\xfe\xff"):
        try:
            return raw.decode("utf-16")
        except UnicodeDecodeError:
            pass  # damaged or cut UTF-16: latin-1 below gives text the caller refuses (NUL bytes)
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        return raw.decode("latin-1")
