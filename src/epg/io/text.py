"""Text that came from a file or the network, made safe to print on a terminal.

A frame path, a dataset name or an LLM answer may hold escape sequences that move the
cursor, retitle the terminal or hide what follows; they are removed before printing.
"""

from __future__ import annotations

import re

_ESCAPE_SEQUENCE = re.compile(
    r"\x1b\[[0-?]*[ -/]*[@-~]"        # CSI: colours, cursor moves
    r"|\x1b\][^\x07\x1b]*(?:\x07|\x1b\\)?"  # OSC: window titles, hyperlinks
    r"|\x1b[PX^_][^\x1b]*(?:\x1b\\)?"  # DCS, SOS, PM, APC strings
    r"|\x1b[@-Z\\-_]"                  # other two-byte escapes
    r"|\x9b[0-?]*[ -/]*[@-~]")          # 8-bit CSI
_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f]")


def printable(text: object, keep_newlines: bool = False) -> str:
    """`text` without terminal escape sequences and control characters (tabs become spaces;
    newlines too unless `keep_newlines`)."""
    s = str(text)
    try:  # a non-UTF-8 file name arrives with surrogate escapes: show its bytes' replacement
        s = s.encode("utf-8", "surrogateescape").decode("utf-8", "replace")
    except UnicodeEncodeError:
        s = s.encode("utf-8", "replace").decode("utf-8")
    s = _ESCAPE_SEQUENCE.sub("", s).replace("\t", " ")
    if not keep_newlines:
        s = s.replace("\r\n", " ").replace("\n", " ").replace("\r", " ")
    return _CONTROL.sub("", s)
