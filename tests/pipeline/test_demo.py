"""``posematcher demo`` on a reduced size (the tiny test network, few views): every stage and its report."""
from __future__ import annotations

import re

from posematcher.demo import run_demo


class TestDemo:
    def test_small_demo(self, gl, tiny_weights, tmp_path):
        lines: list[str] = []
        r = run_demo(tmp_path / "demo", weights=str(tiny_weights), refs=8, queries=3, points=128, size=(160, 120),
                     progress=False, log=lines.append)
        text = "\n".join(lines)
        assert len(re.findall(r"^  query +\d+: ", text, re.M)) == 3          # one line per query
        assert re.search(r"posematcher: ADD\(-S\)@0\.1d = \d+\.\d % of 3 queries", text)
        assert re.search(r"sift: ADD\(-S\)@0\.1d = \d+\.\d %", text)
        assert f"visualisations: {tmp_path / 'demo' / 'viz'}/ (3 PNGs)" in text
        assert r["summary"]["n_queries"] == 3 and r["sift_summary"]["n_queries"] == 3
        assert (tmp_path / "demo" / "eval" / "results.md").is_file()
        assert (tmp_path / "demo" / "data" / "train" / "000001" / "rgb" / "000007.png").is_file()
