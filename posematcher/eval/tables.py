"""Published results tables: Markdown tables of evaluate runs, generated from their result folders.

A *results folder* (``results``, the repository's is ``docs/results/``) holds one folder a published run,
``NAME/``, with the ``summary.json`` that ``posematcher evaluate`` wrote and a ``run.json`` (its settings, weights
id, dataset name, object names and CPU, without machine paths; :func:`publish` writes both from an evaluate
output), and the tables' spec ``tables.json``: ``{TABLE: {"columns": [[TITLE, NAME], ...], "rate": RATE}}`` (RATE
one of :data:`posematcher.eval.metrics.RATES`, default ``add_s_01d``).  In a Markdown document a table stands
between ``<!-- results:TABLE -->`` and ``<!-- /results -->``; :func:`render` regenerates every such table.

``scripts/results_tables.py`` writes and checks the tables of the repository's documents with these functions.

Example:
    >>> text = Path("README.md").read_text()                                                 # doctest: +SKIP
    >>> render(text, read_specs("docs/results"), "docs/results") == text                     # doctest: +SKIP
    True
"""
from __future__ import annotations

import json
import re
from pathlib import Path

__all__ = ["BLOCK", "SPECS_FILE", "load_summary", "object_names", "read_specs", "table", "marked_tables", "render",
           "subset_summary", "publish"]

SPECS_FILE = "tables.json"
# a marked table: group 1 the opening marker, ``name`` the table's name, ``body`` the table, group 4 the closing one
BLOCK = re.compile(r"(<!-- results:(?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- /results -->)", re.S)


def load_summary(results: str | Path, name: str) -> dict:
    """The ``summary.json`` of the published run ``name`` of the results folder ``results``."""
    return json.loads((Path(results) / name / "summary.json").read_text())


def object_names(results: str | Path, name: str) -> dict[str, str]:
    """``{obj_id: object name}`` of the published run ``name`` (its ``run.json``; empty without one)."""
    p = Path(results) / name / "run.json"
    return json.loads(p.read_text()).get("object_names", {}) if p.is_file() else {}


def read_specs(results: str | Path) -> dict:
    """The table specs of the results folder ``results`` (its ``tables.json``)."""
    return json.loads((Path(results) / SPECS_FILE).read_text())


def table(spec: dict, results: str | Path, cite_as: str = "docs/results") -> str:
    """Markdown: one row per object (id, name) and the mean, one column per run of ``spec["columns"]`` (runs of
    ``results``), ``spec["rate"]`` in %, then a line of the queries, seconds per query and result folders (named
    ``cite_as/NAME/``: ``results`` as the documents cite it)."""
    rate = spec.get("rate", "add_s_01d")
    runs = [(title, load_summary(results, name), name) for title, name in spec["columns"]]
    names: dict[str, str] = {}
    for _, _, n in runs:
        names.update(object_names(results, n))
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
                + ", ".join(f"`{cite_as}/{n}/`" for _, _, n in runs) + ").")
    return "\n".join(rows) + "\n"


def marked_tables(text: str) -> list[str]:
    """The names of the tables marked in the Markdown ``text``, in order."""
    return [m.group("name") for m in BLOCK.finditer(text)]


def render(text: str, specs: dict, results: str | Path, cite_as: str = "docs/results") -> str:
    """``text`` with every marked table regenerated (:func:`table`) from its spec among ``specs``
    (:func:`read_specs`) and the runs of ``results``; ValueError for a marked table ``specs`` lacks."""
    def sub(m):
        name = m.group("name")
        if name not in specs:
            raise ValueError(f"results:{name}: no such table in {Path(results) / SPECS_FILE}")
        return m.group(1) + table(specs[name], results, cite_as) + m.group(4)
    return BLOCK.sub(sub, text)


def subset_summary(eval_dir: str | Path, n: int) -> dict:
    """``summary.json`` of the first ``n`` queries of each object of an evaluate output (from its queries.csv,
    in evaluation order), as ``evaluate --max-queries n`` would have written it."""
    import csv
    import math

    from ..data.bop import BopDataset
    from .metrics import rates, summary_dict

    eval_dir = Path(eval_dir)
    by: dict[int, list[dict]] = {}
    with open(eval_dir / "queries.csv", newline="") as fh:
        for r in csv.DictReader(fh):
            by.setdefault(int(r["obj_id"]), []).append(r)

    def f(x):
        v = math.inf if x in ("", "None") else float(x)
        return math.inf if math.isnan(v) else v            # a query without a pose is an infinite error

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


def publish(eval_dir: str | Path, dst: str | Path, max_queries: int | None = None) -> Path:
    """Writes the result folder ``dst`` of the evaluate output ``eval_dir``: its ``summary.json`` (of the first
    ``max_queries`` queries per object only when given, :func:`subset_summary`) and a ``run.json`` of its settings,
    weights, dataset name, object names, failures and this machine's CPU, without the output's machine paths
    (dataset and weights by name, no templates or viz folder).  Returns ``dst``."""
    from ..ops.cpu import cpu_model_name

    src, dst = Path(eval_dir), Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    summary = json.loads((src / "summary.json").read_text()) if max_queries is None else \
        subset_summary(src, max_queries)
    run = json.loads((src / "run.json").read_text())
    objs = {}
    oj = Path(run["dataset"]) / "models" / "objects.json"
    if oj.is_file():
        objs = {k: (v.get("name", "") if isinstance(v, dict) else str(v))
                for k, v in json.loads(oj.read_text()).items()}
    keep = {"config": run["config"], "dataset": Path(run["dataset"]).name, "boxes": run.get("boxes"),
            "weights_id": run.get("weights_id"), "network": run.get("network"), "object_names": objs,
            "cpu": cpu_model_name(), "n_failures": run.get("n_failures"), "failure_reasons": run.get("failure_reasons"),
            "first_queries_per_object": max_queries}
    for k in ("templates_dir", "viz_dir"):
        keep["config"].pop(k, None)
    if isinstance(keep["config"].get("weights"), str) and "/" in keep["config"]["weights"]:
        keep["config"]["weights"] = Path(keep["config"]["weights"]).name
    (dst / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    (dst / "run.json").write_text(json.dumps(keep, indent=1) + "\n")
    return dst
