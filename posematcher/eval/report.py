"""Writing an evaluation's outputs: summary.json, per-object tables (Markdown, CSV), per-query CSV, the BOP
results CSV, accuracy curves (CSV) and PNG plots (matplotlib, Agg backend).

BOP results format (bop_toolkit ``docs/bop_challenge_2019``): one header line ``scene_id,im_id,obj_id,score,R,t,time``
then one line per estimate: ``R`` = 9 numbers row-major and ``t`` = 3 numbers (mm), space-separated, ``time`` =
seconds for the image (the same for every estimate of an image; -1 if unknown).  Queries without a pose are
left out, as BOP expects.
"""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .metrics import ADD_THRESHOLDS, RATES, TRANS_THRESHOLDS_MM

__all__ = ["write_summary", "write_bop_results", "read_bop_results", "write_tables", "write_queries_csv",
           "write_curves", "plot_curves", "plot_rates", "BOP_HEADER"]

BOP_HEADER = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")
_NAMES = {"add_s_01d": "ADD(-S)@0.1d", "proj_5px": "2D proj@5px", "cm5deg5": "5cm 5deg"}


def write_summary(path: str | Path, summary: Mapping[str, Any]) -> Path:
    from .metrics import validate_summary

    validate_summary(dict(summary))
    p = Path(path)
    p.write_text(json.dumps(summary, indent=1) + "\n")
    return p


def write_bop_results(path: str | Path, records: Sequence[Mapping[str, Any]]) -> Path:
    """Writes the estimates of ``records`` (dicts with scene_id, im_id, obj_id, score, R, t, time) that have a
    pose; the image time is the sum of its estimates' times."""
    p = Path(path)
    img_time: dict[tuple[int, int], float] = {}
    for r in records:
        key = (int(r["scene_id"]), int(r["im_id"]))
        img_time[key] = img_time.get(key, 0.0) + float(r.get("time", 0.0))
    with open(p, "w", newline="") as fh:
        fh.write(",".join(BOP_HEADER) + "\n")
        for r in records:
            if r.get("R") is None:
                continue
            R = np.asarray(r["R"], np.float64).reshape(9)
            t = np.asarray(r["t"], np.float64).reshape(3)
            tt = img_time[(int(r["scene_id"]), int(r["im_id"]))]
            fh.write(f"{int(r['scene_id'])},{int(r['im_id'])},{int(r['obj_id'])},{float(r['score']):.6f},"
                     f"{' '.join(f'{x:.8f}' for x in R)},{' '.join(f'{x:.6f}' for x in t)},{tt:.6f}\n")
    return p


def read_bop_results(path: str | Path) -> list[dict]:
    """Reads a BOP results CSV: ``[{scene_id, im_id, obj_id, score, R [3, 3], t [3], time}]`` (ValueError on a
    malformed file)."""
    p = Path(path)
    lines = p.read_text().splitlines()
    if not lines or tuple(lines[0].strip().split(",")) != BOP_HEADER:
        raise ValueError(f"{p}: expected the header {','.join(BOP_HEADER)}")
    out = []
    for k, line in enumerate(lines[1:], 2):
        parts = line.split(",")
        if len(parts) != 7:
            raise ValueError(f"{p}:{k}: expected 7 comma-separated fields, got {len(parts)}")
        R = np.array([float(x) for x in parts[4].split()])
        t = np.array([float(x) for x in parts[5].split()])
        if R.shape != (9,) or t.shape != (3,):
            raise ValueError(f"{p}:{k}: R must have 9 and t 3 space-separated numbers")
        out.append({"scene_id": int(parts[0]), "im_id": int(parts[1]), "obj_id": int(parts[2]),
                    "score": float(parts[3]), "R": R.reshape(3, 3), "t": t, "time": float(parts[6])})
    return out


def write_tables(out: Path, summary: Mapping[str, Any], names: Mapping[str, str], title: str) -> tuple[Path, Path]:
    """``results.md`` (Markdown table) and ``results.csv`` (per object + mean)."""
    rows = [(k, names.get(k, ""), v) for k, v in summary["objects"].items()]
    md = [f"# {title}", "", f"method: `{summary['method']}`, {summary['n_queries']} queries, "
          f"{summary['seconds_per_query'] * 1e3:.0f} ms per query", "",
          "| obj_id | object | n | " + " | ".join(_NAMES[r] for r in RATES) + " |",
          "|---:|---|---:|" + "---:|" * len(RATES)]
    for k, name, v in rows:
        md.append(f"| {k} | {name} | {v['n']} | " + " | ".join(f"{100 * v[r]:.1f}" for r in RATES) + " |")
    md.append("| **mean** | | " + f"{summary['n_queries']} | " +
              " | ".join(f"**{100 * summary['mean'][r]:.1f}**" for r in RATES) + " |")
    md += ["", "Rates in %; a query without a pose counts as a failure; the mean weighs every object equally."]
    pm = out / "results.md"
    pm.write_text("\n".join(md) + "\n")
    pc = out / "results.csv"
    with open(pc, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["obj_id", "object", "n", *RATES])
        for k, name, v in rows:
            w.writerow([k, name, v["n"], *(f"{v[r]:.6f}" for r in RATES)])
        w.writerow(["mean", "", summary["n_queries"], *(f"{summary['mean'][r]:.6f}" for r in RATES)])
    return pm, pc


_Q_COLS = ("scene_id", "im_id", "obj_id", "score", "n_matches", "n_inliers", "err_add", "err_proj", "err_rot",
           "err_trans", "err_add_init", "err_trans_init", "time", "reason", "loc_iou")


def write_queries_csv(path: Path, records: Sequence[Mapping[str, Any]]) -> Path:
    """One row per query: its errors (NaN without a pose; ``*_init`` before the 3D refinement and the depth
    calibration, ``PoseResult.R_init, t_init``), time, reason, and without boxes the IoU of the box the
    localisation gave with the visible box (``loc_iou``; empty with boxes)."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(_Q_COLS)
        for r in records:
            w.writerow([("" if r.get(c) is None else
                         (f"{r[c]:.6g}" if isinstance(r.get(c), float) else r[c])) for c in _Q_COLS])
    return path


def _curves(records, diameters) -> dict[str, dict[str, np.ndarray]]:
    from ..ops import accuracy_curve

    by: dict[str, list] = {}
    for r in records:
        by.setdefault(str(r["obj_id"]), []).append(r)
    out = {}
    for k, rs in sorted(by.items(), key=lambda kv: int(kv[0])):
        def arr(key):
            return np.array([math.nan if r.get(key) is None or not math.isfinite(r[key]) else r[key] for r in rs])
        out[k] = {"trans": accuracy_curve(arr("err_trans"), 1.0, TRANS_THRESHOLDS_MM),
                  "trans_init": accuracy_curve(arr("err_trans_init"), 1.0, TRANS_THRESHOLDS_MM),
                  "add": accuracy_curve(arr("err_add"), float(diameters[int(k)]), ADD_THRESHOLDS)}
    return out


def write_curves(path: Path, records, diameters) -> dict:
    """``curves.csv``: per object, the translation accuracy at 0-100 mm (after and before 3D refinement) and the
    ADD(-S) accuracy at 0-0.5 diameters."""
    cur = _curves(records, diameters)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["obj_id", "curve", "threshold", "accuracy"])
        for k, c in cur.items():
            for name, th in (("trans", TRANS_THRESHOLDS_MM), ("trans_init", TRANS_THRESHOLDS_MM),
                             ("add", ADD_THRESHOLDS)):
                for x, a in zip(th, c[name]):
                    w.writerow([k, name, f"{x:.4g}", f"{a:.6f}"])
    return cur


def plot_curves(out: Path, curves: Mapping[str, Mapping[str, np.ndarray]], names: Mapping[str, str],
                method: str) -> list[Path]:
    """``accuracy_curves.png``: translation accuracy vs threshold per object (solid = final, dashed = before the
    3D refinement and the depth calibration: the paper's refinement figure) and ADD(-S) accuracy vs threshold."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    paths = []
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    cmap = plt.get_cmap("tab20")
    for i, (k, c) in enumerate(curves.items()):
        col = cmap(i % 20)
        lab = names.get(k, "") or f"obj {k}"
        axes[0].plot(TRANS_THRESHOLDS_MM, 100 * c["trans_init"], "--", color=col, lw=1)
        axes[0].plot(TRANS_THRESHOLDS_MM, 100 * c["trans"], "-", color=col, lw=1.5, label=lab)
        axes[1].plot(ADD_THRESHOLDS, 100 * c["add"], "-", color=col, lw=1.5, label=lab)
    axes[0].set(xlabel="translation error threshold (mm)", ylabel="accuracy (%)", ylim=(-2, 102),
                title=f"{method}: translation accuracy (dashed: before refinement)")
    axes[1].set(xlabel="ADD(-S) threshold (fraction of the diameter)", ylabel="accuracy (%)", ylim=(-2, 102),
                title=f"{method}: ADD(-S) accuracy")
    for ax in axes:
        ax.grid(alpha=0.3)
    if len(curves) <= 15:
        axes[1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    p = out / "accuracy_curves.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths


def plot_rates(out: Path, summary: Mapping[str, Any], names: Mapping[str, str]) -> Path:
    """``rates.png``: the three rates per object and their mean (grouped bars)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    keys = list(summary["objects"])
    labels = [names.get(k, "") or k for k in keys] + ["mean"]
    vals = [[summary["objects"][k][r] for k in keys] + [summary["mean"][r]] for r in RATES]
    x = np.arange(len(labels))
    fig, ax = plt.subplots(figsize=(max(5.0, 0.7 * len(labels) + 2), 3.8))
    for j, r in enumerate(RATES):
        ax.bar(x + (j - 1) * 0.27, 100 * np.asarray(vals[j]), 0.27, label=_NAMES[r])
    ax.set_xticks(x, labels, rotation=30, ha="right", fontsize=8)
    ax.set(ylabel="%", ylim=(0, 100), title=f"{summary['method']}: {summary['n_queries']} queries")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    p = out / "rates.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p
