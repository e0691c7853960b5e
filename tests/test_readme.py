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
        exec(compile(code, str(README), "exec"), ns)
        est = ns["est"]
        assert est.ok  # type: ignore[attr-defined]


def test_readme_handwritten_csv_estimates(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The README's hand-written log (its rows repeated for 2 s) goes through `castigliano estimate`."""
    import numpy as np
    from typer.testing import CliRunner

    import castigliano as cg
    from castigliano.cli import app
    from castigliano.io import read_log

    block = re.search(r"```text\n(time,.*?)```", README.read_text(), flags=re.S)
    assert block, "the README shows a hand-written CSV log"
    lines = [ln for ln in block.group(1).splitlines() if ln and ln != "..."]
    header, row = lines[0], lines[1].split(",", 1)[1]
    text = "\n".join([header, *(f"{i / 100:.2f},{row}" for i in range(200))]) + "\n"
    (tmp_path / "mylog.csv").write_text(text)
    res = CliRunner().invoke(app, ["estimate", str(tmp_path / "mylog.csv"), "-o", str(tmp_path / "e.csv")])
    assert res.exit_code == 0, res.output
    est = read_log(tmp_path / "e.csv")
    fz = (est["energy.left.Fz"] + est["energy.right.Fz"]).to_numpy()
    weight = cg.load_model("exo2d").weight
    assert len(est) == 200 and est["energy.ok"].all()
    assert np.abs(fz - weight).max() < 1e-6 * weight  # static: the weight balances
    # a step stance (right foot ahead): the energy split is not the pseudo-inverse's
    assert np.abs(est["energy.left.Fx"] - est["pinv.left.Fx"]).min() > 5.0
