"""A JSON object read from a file (or ``-``: standard input), refused with the reason.

The command lines (``kdqp plan``, ``kdqp view``) read their requests and results through
:func:`read_json_object`, so every file fault reads the same: unreadable, not UTF-8, not
JSON (with a hint when the file ends early), a non-finite number, too deep, not an object.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

__all__ = ["JsonFileError", "read_json_object"]


class JsonFileError(ValueError):
    """A file that is no JSON object; the message names the file and the reason."""


def read_json_object(path: str, what: str = "", *, noun: str = "") -> dict[str, Any]:
    """The JSON object in ``path``.

    Args:
        path: A file path, or ``-`` for standard input.
        what: What the file holds, put before its path in messages (``result``).
        noun: How to call the object when it is not one (``a request``).

    Raises:
        JsonFileError: naming the file and the fault.
    """
    label = f"{what} {path}" if what else path
    try:
        text = sys.stdin.read() if path == "-" else Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise JsonFileError(f"cannot read {label}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise JsonFileError(f"{label} is not UTF-8 text") from None

    def refuse(name: str) -> Any:
        raise JsonFileError(f"{label}: non-finite number {name} (JSON allows finite numbers "
                            "only)")

    try:
        doc = json.loads(text, parse_constant=refuse)
    except json.JSONDecodeError as exc:
        end = " (the file ends early: truncated?)" if exc.pos >= len(text.rstrip()) else ""
        raise JsonFileError(f"{label} is not valid JSON: {exc.msg} (line {exc.lineno}, "
                            f"column {exc.colno}){end}") from None
    except RecursionError:
        raise JsonFileError(f"{label}: JSON nesting too deep") from None
    if not isinstance(doc, dict):
        shape = f"{noun} is a JSON object" if noun else "expected a JSON object"
        raise JsonFileError(f"{label}: {shape}, not {type(doc).__name__}")
    return doc
