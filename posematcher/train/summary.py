"""A run's summary from its CSV logs: ``RUN_DIR/summary.json`` and ``RUN_DIR/loss_curve.png``.

``summary.json``: ``steps`` (last logged step), ``total_steps`` and ``finished`` (from the newest checkpoint),
``samples`` (samples seen), ``hours`` (training time, summed over the run's resumptions), ``samples_per_s`` (median of the
logged steps), ``loss_first`` / ``loss_last`` (means of the first / last 5% of the logged steps, at least one
row), ``val`` (the last validation row) and ``val_best`` (the best value of each validation metric).

Usage: ``python -m posematcher train-summary RUN_DIR`` (the trainer also refreshes it when a process of the run ends
and at epoch ends).  ``posematcher train-summary RUN_DIR --publish DIR --name NAME`` also writes the files that
ship next to published weights (:func:`publish_run`: ``NAME.train_config.json``, ``NAME.train_summary.json``,
``NAME.loss_curve.png``, ``NAME.val.csv``) with every path made relative (:func:`portable_path`), so that no
published file carries a machine's paths.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import statistics
from pathlib import Path
from typing import Any

from .logger import read_csv

__all__ = ["summarize", "write_summary", "portable_path", "publish_run", "CONFIG_PATH_FIELDS"]

# The TrainConfig fields that hold paths (made relative in published configs).
CONFIG_PATH_FIELDS = ("data", "out", "val_data", "init_weights")


def _num(s: str) -> float:
    try:
        return float(s)
    except (TypeError, ValueError):
        return float("nan")


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def summarize(run_dir: str | Path) -> dict[str, Any]:
    """The summary dict of ``run_dir`` (see the module docstring)."""
    d = Path(run_dir)
    if not d.is_dir():
        raise ValueError(f"run_dir: no such directory {str(d)!r}")
    rows = read_csv(d / "log.csv")
    val = read_csv(d / "val.csv")
    out: dict[str, Any] = {"run_dir": str(d), "steps": 0, "samples": 0, "hours": 0.0}
    cfg_path = d / "config.json"
    cfg = json.loads(cfg_path.read_text()) if cfg_path.is_file() else {}
    if cfg:
        out.update(model=cfg.get("model"), batch_size=cfg.get("batch_size"), precision=cfg.get("precision"))
    from .checkpoint import latest_checkpoint, load_checkpoint

    ck = latest_checkpoint(d / "checkpoints")
    world = 1
    if ck is not None:
        st = load_checkpoint(ck).state
        world = int(st.get("world_size", 1))
        out.update(total_steps=int(st["total_steps"]), checkpoint_step=int(ck.stem.split("_")[1]),
                   finished=int(ck.stem.split("_")[1]) >= int(st["total_steps"]), world_size=world,
                   samples=int(st.get("samples_seen", 0)), hours=float(st.get("train_seconds", 0.0)) / 3600.0)
    if rows:
        steps = [int(_num(r["step"])) for r in rows]
        loss = [_num(r.get("loss", "")) for r in rows]
        out["steps"] = steps[-1]
        out["hours"] = max(out["hours"], _num(rows[-1].get("hours", "0")))
        if not out["samples"] and cfg.get("batch_size"):
            out["samples"] = steps[-1] * int(cfg["batch_size"]) * world
        sps = [x for x in (_num(r.get("samples_per_s", "")) for r in rows) if math.isfinite(x)]
        out["samples_per_s"] = statistics.median(sps) if sps else None
        k = max(1, len(rows) // 20)
        head = [x for x in loss[:k] if math.isfinite(x)]
        tail = [x for x in loss[-k:] if math.isfinite(x)]
        out["loss_first"] = _finite(statistics.fmean(head)) if head else None
        out["loss_last"] = _finite(statistics.fmean(tail)) if tail else None
    if val:
        last = {k: _num(v) for k, v in val[-1].items()}
        out["val"] = {k: _finite(v) for k, v in last.items()}
        best = {}
        for key in last:
            if key in ("step", "epoch"):
                continue
            xs = [_num(r.get(key, "")) for r in val]
            xs = [x for x in xs if math.isfinite(x)]
            if xs:
                best[key] = max(xs)
        out["val_best"] = best
    return out


def _running_mean(ys: list[float], win: int) -> list[float]:
    """Centred running mean over ``win`` entries, ignoring non-finite ones (nan where a window has none)."""
    if win <= 1:
        return ys
    out, h = [], win // 2
    for i in range(len(ys)):
        w = [y for y in ys[max(0, i - h):i + h + 1] if math.isfinite(y)]
        out.append(sum(w) / len(w) if w else float("nan"))
    return out


def _plot(run_dir: Path, rows: list[dict[str, str]], val: list[dict[str, str]], path: Path) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt
    except Exception:
        return False
    steps = [_num(r["step"]) for r in rows]
    fig, axes = plt.subplots(1, 2 if val else 1, figsize=(11 if val else 6, 4), squeeze=False)
    ax = axes[0][0]
    loss_keys = [k for k in rows[0] if k.startswith("loss")]
    win = max(1, len(rows) // 100)          # a centred running mean: per-step losses are too noisy to read
    for k in loss_keys:
        ys = [_num(r.get(k, "")) for r in rows]
        if any(math.isfinite(y) and y > 0 for y in ys):
            line, = ax.plot(steps, _running_mean(ys, win), label=k if win == 1 else f"{k} (mean of {win})",
                            linewidth=1.5 if k == "loss" else 0.9)
            if win > 1 and k == "loss":
                ax.plot(steps, ys, color=line.get_color(), linewidth=0.5, alpha=0.2)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    if all(_num(r.get("loss", "nan")) > 0 for r in rows):
        ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(run_dir.name)
    if val:
        ax2 = axes[0][1]
        vs = [_num(r["step"]) for r in val]
        counts = []
        for k in val[0]:
            if k in ("step", "epoch"):
                continue
            ys = [_num(r.get(k, "")) for r in val]
            if any(math.isfinite(y) and y > 1.0 for y in ys):     # a count (matches per sample), not a rate
                counts.append((k, ys))
                continue
            ax2.plot(vs, ys, marker="o", label=k)
        for k, ys in counts:
            ax3 = ax2.twinx()
            ax3.plot(vs, ys, marker="s", linestyle="--", color="0.4", label=k)
            ax3.set_ylabel(k)
            ax3.legend(fontsize=8, loc="upper center")
        ax2.set_xlabel("step")
        ax2.set_ylabel("validation")
        ax2.set_ylim(-0.02, 1.02)
        ax2.grid(True, alpha=0.3)
        ax2.legend(fontsize=8)
    fig.tight_layout()
    from ..fileio import atomic_write

    try:
        atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=100, format="png"))
    finally:
        plt.close(fig)
    return True


def write_summary(run_dir: str | Path) -> dict[str, Any]:
    """Writes ``summary.json`` and (when matplotlib imports and there are rows) ``loss_curve.png``."""
    from ..fileio import atomic_write_text

    d = Path(run_dir)
    s = summarize(d)
    rows = read_csv(d / "log.csv")
    if rows:
        s["loss_curve"] = "loss_curve.png" if _plot(d, rows, read_csv(d / "val.csv"), d / "loss_curve.png") else None
    atomic_write_text(d / "summary.json", json.dumps(s, indent=2) + "\n")
    return s


def portable_path(path: str, root: str | Path | None = None) -> str:
    """``path`` as it may appear in a published file: "" stays ""; a path under ``root`` (default: the current
    directory) becomes relative to it; any other absolute path keeps its last two components
    (``/mnt/x/cache/train_bop`` -> ``cache/train_bop``).  POSIX separators."""
    if not path:
        return path
    p = Path(os.path.normpath(path))
    if not p.is_absolute():
        return p.as_posix()
    base = Path(os.path.abspath(root if root is not None else os.getcwd()))
    try:
        rel = p.relative_to(base)
    except ValueError:
        rel = Path(*p.parts[-2:]) if len(p.parts) > 2 else Path(p.name)
    return rel.as_posix() if rel.parts else "."


def publish_run(run_dir: str | Path, dest: str | Path, name: str, root: str | Path | None = None) -> list[Path]:
    """Writes the files that ship next to a run's published weights into ``dest``: ``NAME.train_config.json``
    (the run's ``config.json``, :data:`CONFIG_PATH_FIELDS` through :func:`portable_path`),
    ``NAME.train_summary.json`` (:func:`summarize`, ``run_dir`` likewise) and, when the run has them,
    ``NAME.loss_curve.png`` and ``NAME.val.csv``.  Returns the written paths."""
    from ..fileio import atomic_write_text

    d, out = Path(run_dir), Path(dest)
    if not name or "/" in name or name.startswith("."):
        raise ValueError(f"name: expected a file name stem like 'cpu_small', got {name!r}")
    cfg_path = d / "config.json"
    if not cfg_path.is_file():
        raise ValueError(f"run_dir: {str(d)!r} has no config.json (expected a training run directory)")
    cfg = json.loads(cfg_path.read_text())
    for key in CONFIG_PATH_FIELDS:
        if isinstance(cfg.get(key), str):
            cfg[key] = portable_path(cfg[key], root)
    summary = summarize(d)
    summary["run_dir"] = portable_path(str(d.absolute()), root)
    out.mkdir(parents=True, exist_ok=True)
    written = [out / f"{name}.train_config.json", out / f"{name}.train_summary.json"]
    atomic_write_text(written[0], json.dumps(cfg, indent=2, sort_keys=True) + "\n")
    atomic_write_text(written[1], json.dumps(summary, indent=2) + "\n")
    for src, suffix in ((d / "loss_curve.png", "loss_curve.png"), (d / "val.csv", "val.csv")):
        if src.is_file():
            shutil.copyfile(src, out / f"{name}.{suffix}")
            written.append(out / f"{name}.{suffix}")
    return written
