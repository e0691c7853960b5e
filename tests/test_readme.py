"""The README's tour must run as written."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_blocks_run() -> None:
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "the README has a Python tour"
    for code in blocks:
        ns: dict[str, object] = {}
        exec(compile(code, str(README), "exec"), ns)  # noqa: S102
        est = ns["est"]
        assert est.ok  # type: ignore[attr-defined]
