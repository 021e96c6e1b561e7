"""Reading JSON-lines files whose every line must be a JSON object (transcripts, script
replies, training examples, benchmark trials): one error naming the file and the line."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any


def read_objects(path: str | Path, error: Callable[[str], Exception], what: str = "file") -> list[tuple[int, dict[str, Any]]]:
    """``(line number, object)`` for every non-blank line of ``path``. A file that cannot be
    read, a line that is not JSON, or one that is not an object raises ``error(message)``;
    ``what`` names the file in the message ("the transcript", "the script file", ...)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"cannot read {what} {p}: {getattr(exc, 'strerror', None) or exc}") from None
    out = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as exc:
            raise error(f"{p}:{n}: not a JSON line ({exc.msg})") from None
        if not isinstance(obj, dict):
            raise error(f"{p}:{n}: a record must be a JSON object, not {type(obj).__name__}")
        out.append((n, obj))
    return out
