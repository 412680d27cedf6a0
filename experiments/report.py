"""The one way the experiment scripts publish a report: write it, then print it."""

from __future__ import annotations

import os


def write_report(text: str, path: str) -> None:
    """Write `text` to `path` (creating its folder) and print it."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        f.write(text)
    print(text)
