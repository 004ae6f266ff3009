"""The published results tables (README.md, docs/training.md) are generated from committed result files."""
from __future__ import annotations

import json

from tests.factories import load_script



def _tables():
    return load_script("results_tables")


def test_tables_match_their_result_files():
    mod = _tables()
    specs = mod.specs()
    used = set()
    for doc in mod.DOCS:
        text = doc.read_text()
        assert mod.render(text, specs) == text, f"{doc.name}: a results table differs from docs/results/"
        used |= {m.group("name") for m in mod._BLOCK.finditer(text)}
    assert used, "no results table is marked in README.md or docs/training.md"


def test_every_table_run_has_a_valid_summary():
    from posematcher.eval.metrics import validate_summary

    mod = _tables()
    for spec in mod.specs().values():
        for _, name in spec["columns"]:
            s = json.loads((mod.RESULTS / name / "summary.json").read_text())
            validate_summary(s)
            run = json.loads((mod.RESULTS / name / "run.json").read_text())
            assert "/work/" not in json.dumps(run) and run["cpu"], name       # no machine paths; the CPU named


def test_a_changed_figure_is_caught(tmp_path, monkeypatch):
    mod = _tables()
    spec = next(iter(mod.specs().values()))
    name = spec["columns"][0][1]
    text = "<!-- results:t -->\n" + mod.table(spec) + "<!-- /results -->\n"
    s = mod.load(name)
    k = next(iter(s["objects"]))
    s["objects"][k]["add_s_01d"] = 1.0 - s["objects"][k]["add_s_01d"] + 1e-3 if s["objects"][k]["add_s_01d"] < 0.5 \
        else 0.0
    monkeypatch.setattr(mod, "load", lambda n: s if n == name else json.loads((mod.RESULTS / n / "summary.json").read_text()))
    assert mod.render(text, {"t": spec}) != text
