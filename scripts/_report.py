"""What every script ends with: its result as one JSON object on stdout, optionally a file."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def emit_json(result: Any, path: str | Path | None = None) -> None:
    """Print ``result`` as indented JSON; also write it to ``path`` if given."""
    text = json.dumps(result, indent=2)
    print(text)
    if path:
        Path(path).write_text(text + "\n")
