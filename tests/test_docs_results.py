"""The published results tables (README.md, docs/*.md) are generated from committed result files
(posematcher.eval.tables; scripts/results_tables.py writes and checks them)."""
from __future__ import annotations

import fnmatch
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

from posematcher.eval import tables

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"


def _documents() -> list[Path]:
    """The documents scripts/results_tables.py writes the tables of."""
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def test_tables_match_their_result_files():
    specs = tables.read_specs(RESULTS)
    used = set()
    for doc in _documents():
        text = doc.read_text()
        assert tables.render(text, specs, RESULTS) == text, f"{doc.name}: a results table differs from docs/results/"
        used |= set(tables.marked_tables(text))
    assert used, "no results table is marked in README.md or docs/*.md"


def test_the_script_checks_the_tables():
    """scripts/results_tables.py check, run as documented (from the root, PYTHONPATH=.): the tables are current."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "scripts/results_tables.py", "check"], cwd=ROOT, env=env,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_every_table_run_has_a_valid_summary():
    from posematcher.eval.metrics import validate_summary

    for spec in tables.read_specs(RESULTS).values():
        for _, name in spec["columns"]:
            validate_summary(tables.load_summary(RESULTS, name))
            run = json.loads((RESULTS / name / "run.json").read_text())
            assert "/work/" not in json.dumps(run) and run["cpu"], name       # no machine paths; the CPU named


def test_a_changed_figure_is_caught(tmp_path):
    name, spec = next(iter(tables.read_specs(RESULTS).items()))
    text = f"<!-- results:{name} -->\n" + tables.table(spec, RESULTS) + "<!-- /results -->\n"
    copy = tmp_path / "results"
    for _, run in spec["columns"]:
        shutil.copytree(RESULTS / run, copy / run)
    assert tables.render(text, {name: spec}, copy) == text
    run = spec["columns"][0][1]
    s = tables.load_summary(copy, run)
    k = next(iter(s["objects"]))
    s["objects"][k]["add_s_01d"] = 1.0 - s["objects"][k]["add_s_01d"] + 1e-3 if s["objects"][k]["add_s_01d"] < 0.5 \
        else 0.0
    (copy / run / "summary.json").write_text(json.dumps(s))
    assert tables.render(text, {name: spec}, copy) != text


# ---- every kept result folder is cited, every cited one exists ---------------------------------------------
CITING = ("README.md", "CHANGELOG.md", "bench/README.md", "posematcher/weights/README.md", "train_runs/README.md")
NOT_RESULTS = {tables.SPECS_FILE}       # the results tables' spec (posematcher.eval.tables), not a result


def _docs_text() -> str:
    files = [ROOT / f for f in CITING] + sorted((ROOT / "docs").glob("*.md"))
    return "\n".join(p.read_text() for p in files if p.is_file())


def _expand(pattern: str) -> list[str]:
    """``a{b,c}d*`` -> the glob patterns ``abd*``, ``acd*``."""
    m = re.search(r"\{([^{}]*)\}", pattern)
    if not m:
        return [pattern]
    return [q for alt in m.group(1).split(",") for q in _expand(pattern[:m.start()] + alt + pattern[m.end():])]


def _citations(text: str) -> list[str]:
    """The ``docs/results/...`` paths the docs name (the first path component: a folder or file of it)."""
    out = []
    for tok in re.findall(r"docs/results/([\w.\-*{},]+)", text):
        out.append(tok.split("/")[0].rstrip(".,"))
    return out


def test_every_kept_result_is_cited_and_every_citation_exists():
    text = _docs_text()
    kept = sorted(p.name for p in RESULTS.iterdir() if p.name not in NOT_RESULTS)
    cites = _citations(text)
    # a pattern names a group of folders (``val_xfpd_dc1_rolls*_first3``); ``docs/results/*/run.json`` names them
    # all, not one
    patterns = [q for c in cites if any(ch in c for ch in "*{") for q in _expand(c) if len(q.replace("*", "")) >= 3]
    # names written with braces outside a docs/results/ path (``pruning_recall_{xfpd,xfp,xf}.json``)
    braced = [q for b in re.findall(r"[\w.\-]*\{[\w,.\-]+\}[\w.\-]*", text) for q in _expand(b)]
    missing = sorted({c for c in cites if not any(ch in c for ch in "*{") and c and not (RESULTS / c).exists()})
    assert not missing, f"docs cite result folders that are not in docs/results/: {missing}"
    for p in patterns:
        assert any(fnmatch.fnmatch(k, p) for k in kept), f"docs cite docs/results/{p}, which matches nothing"
    uncited = [k for k in kept if not re.search(r"(?<![\w-])" + re.escape(k) + r"(?![\w-])", text)
               and not any(fnmatch.fnmatch(k, p) for p in patterns) and k not in braced]
    assert not uncited, f"result files no document cites (remove them; the history keeps them): {uncited}"


def test_the_citation_check_catches_both_kinds(tmp_path):
    assert _expand("pruning_recall_{xfpd,xf}.json") == ["pruning_recall_xfpd.json", "pruning_recall_xf.json"]
    assert _citations("see `docs/results/hope_xfpd/` and docs/results/val_xfpd_dc1_rolls*_first3/.") == \
        ["hope_xfpd", "val_xfpd_dc1_rolls*_first3"]
