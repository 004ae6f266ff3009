#!/usr/bin/env python
"""The results tables of README.md and docs/*.md, generated from the committed result files
(:mod:`posematcher.eval.tables`).

Each published run is a folder ``docs/results/NAME/`` with the ``summary.json`` that ``posematcher evaluate`` wrote
(and ``run.json``: its settings, weights id, dataset name and CPU; ``publish`` writes both from an evaluate output
folder).  ``docs/results/tables.json`` names each table: its runs (columns) and the rate shown.  In a Markdown file
a table stands between ``<!-- results:TABLE -->`` and ``<!-- /results -->``.  From the repository root, with the
package installed or ``PYTHONPATH=.``:

    PYTHONPATH=. python scripts/results_tables.py publish EVAL_DIR NAME [--max-queries N]   # -> docs/results/NAME
                                                                # (N: its first N queries per object only)
    PYTHONPATH=. python scripts/results_tables.py write         # regenerate every marked table in place
    PYTHONPATH=. python scripts/results_tables.py check         # exit 1 if a table differs from its files
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from posematcher.eval import tables

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "docs" / "results"


def documents() -> list[Path]:
    """The documents whose marked tables this script writes and checks: README.md and docs/*.md."""
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="scripts/results_tables.py", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("publish", help="an evaluate output's results -> docs/results/NAME")
    p.add_argument("eval_dir")
    p.add_argument("name")
    p.add_argument("--max-queries", type=int, default=None, help="its first N queries per object only")
    sub.add_parser("write", help="regenerate every marked table in place")
    sub.add_parser("check", help="exit 1 if a table differs from its result files")
    a = ap.parse_args(argv)
    if a.cmd == "publish":
        print(tables.publish(a.eval_dir, RESULTS / a.name, a.max_queries))
        return 0
    specs, bad = tables.read_specs(RESULTS), []
    for doc in documents():
        text = doc.read_text()
        try:
            new = tables.render(text, specs, RESULTS)
        except ValueError as exc:
            print(f"{doc.relative_to(ROOT)}: {exc}", file=sys.stderr)
            return 2
        if new != text:
            if a.cmd == "write":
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
