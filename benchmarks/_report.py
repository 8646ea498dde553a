"""What the small benchmarks share: writing a results document, naming a checkout's commit."""

from __future__ import annotations

import json
import subprocess
from collections.abc import Callable
from pathlib import Path


def write(doc: dict, out: Path, markdown: Callable[[dict], str]) -> None:
    """``doc`` as ``out`` (JSON) and ``out`` with ``.md`` (``markdown(doc)``), which is also
    printed."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2) + "\n")
    text = markdown(doc)
    out.with_suffix(".md").write_text(text)
    print(text)


def heading(title: str, res: dict) -> list[str]:
    """A results document's first lines: the title, then the command, hardware and date of
    ``res`` (its ``command``, ``hardware`` and ``date``), each followed by a blank line."""
    return [f"# {title}", "", f"Command: `{res['command']}`; {res['hardware']}; {res['date']}.",
            ""]


def short_rev(path: Path) -> str:
    """The short commit hash of the checkout at ``path`` (``"?"`` outside git)."""
    return subprocess.run(["git", "-C", str(path), "rev-parse", "--short", "HEAD"],
                          capture_output=True, text=True, check=False).stdout.strip() or "?"
