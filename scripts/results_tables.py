#!/usr/bin/env python
"""The results tables of README.md and docs/*.md, generated from the committed result files.

Each published run is a folder ``docs/results/NAME/`` with the ``summary.json`` that ``posematcher evaluate`` wrote
(and ``run.json``: its settings, weights id, dataset name and CPU; ``scripts/results_tables.py publish`` writes
both from an evaluate output folder).  ``docs/results/tables.json`` names each table: its runs (columns) and the
rate shown.  In a Markdown file a table stands between ``<!-- results:TABLE -->`` and ``<!-- /results -->``.

    python scripts/results_tables.py publish EVAL_DIR NAME [--max-queries N]   # a run's results -> docs/results/NAME
                                                                # (N: its first N queries per object only)
    python scripts/results_tables.py write                      # regenerate every marked table in place
    python scripts/results_tables.py check                      # exit 1 if a table differs from its files
"""
from __future__ import annotations

import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "docs" / "results"
DOCS = [ROOT / "README.md", ROOT / "docs" / "training.md"]
_BLOCK = re.compile(r"(<!-- results:(?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- /results -->)", re.S)


def load(name: str) -> dict:
    return json.loads((RESULTS / name / "summary.json").read_text())


def _names(run: str) -> dict[str, str]:
    p = RESULTS / run / "run.json"
    return json.loads(p.read_text()).get("object_names", {}) if p.is_file() else {}


def table(spec: dict) -> str:
    """Markdown: one row per object (id, name) and the mean, one column per run, ``spec["rate"]`` in %."""
    rate = spec.get("rate", "add_s_01d")
    runs = [(title, load(name), name) for title, name in spec["columns"]]
    names: dict[str, str] = {}
    for _, _, n in runs:
        names.update(_names(n))
    ids = sorted({k for _, s, _ in runs for k in s["objects"]}, key=int)
    head = "| obj_id | object | " + " | ".join(t for t, _, _ in runs) + " |"
    sep = "|---:|---|" + "---:|" * len(runs)
    rows = [head, sep]
    for k in ids:
        cells = [f"{100 * s['objects'][k][rate]:.1f}" if k in s["objects"] else "" for _, s, _ in runs]
        rows.append(f"| {k} | {names.get(k, '')} | " + " | ".join(cells) + " |")
    rows.append("| **mean** | | " + " | ".join(f"**{100 * s['mean'][rate]:.1f}**" for _, s, _ in runs) + " |")
    q = " / ".join(str(s["n_queries"]) for _, s, _ in runs)
    t = " / ".join(f"{s['seconds_per_query']:.2f}" for _, s, _ in runs)
    rows.append("")
    rows.append(f"Queries: {q}; seconds per query: {t} (result files: "
                + ", ".join(f"`docs/results/{n}/`" for _, _, n in runs) + ").")
    return "\n".join(rows) + "\n"


def render(text: str, specs: dict) -> str:
    def sub(m):
        name = m.group("name")
        if name not in specs:
            raise SystemExit(f"results:{name}: no such table in docs/results/tables.json")
        return m.group(1) + table(specs[name]) + m.group(4)
    return _BLOCK.sub(sub, text)


def specs() -> dict:
    return json.loads((RESULTS / "tables.json").read_text())


def subset_summary(eval_dir: Path, n: int) -> dict:
    """``summary.json`` of the first ``n`` queries of each object of an evaluate output (from its queries.csv,
    in evaluation order), as ``evaluate --max-queries n`` would have written it."""
    import csv
    import math

    sys.path.insert(0, str(ROOT))
    from posematcher.eval.metrics import rates, summary_dict

    by: dict[int, list[dict]] = {}
    with open(eval_dir / "queries.csv", newline="") as fh:
        for r in csv.DictReader(fh):
            by.setdefault(int(r["obj_id"]), []).append(r)

    def f(x):
        v = math.inf if x in ("", "None") else float(x)
        return math.inf if math.isnan(v) else v            # a query without a pose is an infinite error

    from posematcher.data.bop import BopDataset

    ds = BopDataset(json.loads((eval_dir / "run.json").read_text())["dataset"], split="test")
    per, secs, cnt = {}, 0.0, 0
    for oid, rs in by.items():
        rs = rs[:n]
        d = ds.diameter(oid)
        per[oid] = {**rates([f(r["err_add"]) for r in rs], [f(r["err_proj"]) for r in rs],
                            [f(r["err_rot"]) for r in rs], [f(r["err_trans"]) for r in rs], d), "n": len(rs)}
        secs += sum(float(r["time"]) for r in rs)
        cnt += len(rs)
    return summary_dict(json.loads((eval_dir / "summary.json").read_text())["method"], per, secs / max(cnt, 1))


def publish(eval_dir: str, name: str, max_queries: int | None = None) -> Path:
    src = Path(eval_dir)
    dst = RESULTS / name
    dst.mkdir(parents=True, exist_ok=True)
    summary = json.loads((src / "summary.json").read_text()) if max_queries is None else \
        subset_summary(src, max_queries)
    run = json.loads((src / "run.json").read_text())
    objs = {}
    oj = Path(run["dataset"]) / "models" / "objects.json"
    if oj.is_file():
        objs = {k: (v.get("name", "") if isinstance(v, dict) else str(v)) for k, v in json.loads(oj.read_text()).items()}
    sys.path.insert(0, str(ROOT))
    from posematcher.ops.cpu import cpu_model_name

    cpu = cpu_model_name()
    keep = {"config": run["config"], "dataset": Path(run["dataset"]).name, "boxes": run.get("boxes"),
            "weights_id": run.get("weights_id"), "network": run.get("network"), "object_names": objs, "cpu": cpu,
            "n_failures": run.get("n_failures"), "failure_reasons": run.get("failure_reasons"),
            "first_queries_per_object": max_queries}
    for k in ("templates_dir", "viz_dir"):
        keep["config"].pop(k, None)
    if isinstance(keep["config"].get("weights"), str) and "/" in keep["config"]["weights"]:
        keep["config"]["weights"] = Path(keep["config"]["weights"]).name
    (dst / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    (dst / "run.json").write_text(json.dumps(keep, indent=1) + "\n")
    return dst


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in ("publish", "write", "check"):
        print(__doc__, file=sys.stderr)
        return 2
    if argv[0] == "publish":
        n = int(argv[argv.index("--max-queries") + 1]) if "--max-queries" in argv else None
        print(publish(argv[1], argv[2], n))
        return 0
    sp, bad = specs(), []
    for doc in DOCS:
        text = doc.read_text()
        new = render(text, sp)
        if new != text:
            if argv[0] == "write":
                doc.write_text(new)
                print(f"wrote {doc.relative_to(ROOT)}")
            else:
                bad.append(str(doc.relative_to(ROOT)))
    if bad:
        print(f"results tables differ from docs/results/ in: {', '.join(bad)} (run scripts/results_tables.py write)",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
