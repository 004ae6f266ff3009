"""Metrics logging of the rank-0 process: CSV files (always) and TensorBoard (when ``tensorboard`` is installed).

A resumed run truncates its CSV files to the rows of the checkpoint's step or earlier, so the files of an
interrupted-then-resumed run have the same rows as those of an uninterrupted one.
"""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any, Mapping

from ..fileio import atomic_write

__all__ = ["CSVLogger", "TensorBoardLogger", "read_csv"]


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return str(int(v))
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else str(v)
    return str(v)


def read_csv(path: str | Path) -> list[dict[str, str]]:
    """The complete rows of a CSV log (a torn last line of a killed writer is dropped)."""
    p = Path(path)
    if not p.is_file():
        return []
    text = p.read_text()
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines = lines[:-1]
    rows = list(csv.reader(io.StringIO("".join(lines))))
    if not rows:
        return []
    header, body = rows[0], rows[1:]
    return [dict(zip(header, r)) for r in body if len(r) == len(header)]


class CSVLogger:
    """Appends rows to a CSV file; the first row (or the existing header) fixes the columns.

    Args:
        path: the CSV file.
        keep_until_step: None = start a new file; an int = keep the existing rows whose ``step`` is
            ``<= keep_until_step`` (a resumed run) and append after them.
    """

    def __init__(self, path: str | Path, keep_until_step: int | None = None) -> None:
        self.path = Path(path)
        self.columns: list[str] | None = None
        self._dropped: set[str] = set()
        rows: list[dict[str, str]] = []
        if keep_until_step is not None and self.path.is_file():
            with open(self.path, newline="") as fh:
                header = next(csv.reader(fh), None)
            rows = [r for r in read_csv(self.path) if r.get("step", "").isdigit() and int(r["step"]) <= keep_until_step]
            self.columns = header

        def write(tmp: Path) -> None:
            with open(tmp, "w", newline="") as fh:
                if self.columns:
                    w = csv.writer(fh)
                    w.writerow(self.columns)
                    for r in rows:
                        w.writerow([r.get(c, "") for c in self.columns])

        atomic_write(self.path, write)
        self._fh = open(self.path, "a", newline="")
        self._w = csv.writer(self._fh)

    def log(self, row: Mapping[str, Any]) -> None:
        if self.columns is None:
            self.columns = list(row)
            self._w.writerow(self.columns)
        extra = set(row) - set(self.columns) - self._dropped
        if extra:  # columns are fixed by the header; keep the file rectangular
            self._dropped |= extra
        self._w.writerow([_fmt(row[c]) if c in row else "" for c in self.columns])
        self._fh.flush()

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()


class TensorBoardLogger:
    """Scalars to TensorBoard when ``torch.utils.tensorboard`` imports (the ``tensorboard`` package); else a no-op."""

    def __init__(self, log_dir: str | Path) -> None:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except Exception:  # tensorboard is an optional extra
            self._w = None
        else:
            self._w = SummaryWriter(str(log_dir))

    @property
    def enabled(self) -> bool:
        return self._w is not None

    def log(self, prefix: str, row: Mapping[str, Any], step: int) -> None:
        if self._w is None:
            return
        for k, v in row.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool) and k != "step":
                self._w.add_scalar(f"{prefix}/{k}", v, step)

    def close(self) -> None:
        if self._w is not None:
            self._w.close()
