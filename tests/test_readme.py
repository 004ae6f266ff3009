"""README.md's quick start runs as written (on a small rendered BOP set instead of the HOPE benchmark)."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _snippet() -> str:
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    assert len(blocks) == 1, f"expected one Python quick start in README.md, found {len(blocks)}"
    return blocks[0]


def test_quick_start_runs(tmp_path, capsys):
    from posematcher.eval.synthetic import make_synthetic_benchmark, textured_box

    bop = tmp_path / "bop"
    make_synthetic_benchmark([textured_box()], str(bop), n_refs=12, n_queries=1, size=(160, 120), seed=0)
    code = _snippet()
    assert 'bop = "data/hope_oneshot"' in code
    ns: dict = {}
    code = code.replace('"data/hope_oneshot"', repr(str(bop))).replace("views=100", "views=12")   # a quick run
    exec(compile(code, "README.md", "exec"), ns)
    res = ns["res"]
    # a pose of the box (shipped weights on a textured procedural object), or a reason; printed as documented
    assert (res.R is None) == (res.t is None) and (res.R is not None or res.reason)
    assert ns["views"].source["views"] == 12 and ns["template"].num_points > 0   # onboarded from the mesh
    if res.R is not None:
        assert res.R.shape == (3, 3) and res.t.shape == (3,) and np.isfinite(res.t).all()
    assert capsys.readouterr().out.strip()
