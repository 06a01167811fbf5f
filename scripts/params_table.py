"""Print the run-parameter table of the README from ``RunParams``; ``--write`` updates it.

.venv/bin/python scripts/params_table.py --write
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from slam_core.config import RunParams

README = Path(__file__).resolve().parents[1] / "README.md"
START, END = "<!-- params-table:start -->", "<!-- params-table:end -->"


def _bounds(info: Any) -> str:
    parts = []
    for m in info.metadata:
        for attr, sym in (("ge", ">="), ("gt", ">"), ("le", "<="), ("lt", "<")):
            if getattr(m, attr, None) is not None:
                parts.append(f"{sym} {getattr(m, attr)}")
    return ", ".join(parts)


def _rows(model: type[BaseModel], prefix: str = "") -> list[str]:
    rows = []
    for name, info in model.model_fields.items():
        annotation = info.annotation
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            rows += _rows(annotation, prefix + name + ".")
            continue
        default = info.get_default(call_default_factory=True)
        shown = f"{default:.6g}" if isinstance(default, float) else repr(default)
        kind = str(annotation).replace("typing.", "").replace("<class '", "").replace("'>", "")
        kind = kind.replace("|", "or")
        desc = (info.description or "").replace("|", "\\|")
        rows.append(f"| `{prefix}{name}` | {kind} | `{shown}` | {_bounds(info)} | {desc} |")
    return rows


def table() -> str:
    head = ["| parameter | type | default | bounds | meaning |", "|---|---|---|---|---|"]
    return "\n".join(head + _rows(RunParams))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--write", action="store_true", help="update README.md in place")
    args = parser.parse_args()
    text = table()
    if not args.write:
        print(text)
        return 0
    readme = README.read_text()
    start, end = readme.index(START) + len(START), readme.index(END)
    README.write_text(readme[:start] + "\n" + text + "\n" + readme[end:])
    return 0


if __name__ == "__main__":
    sys.exit(main())
