"""What the repository may hold: no checkpoint outside the shipped weights (and the one resumable checkpoint of a run
in progress, train_runs/active/)."""
from __future__ import annotations

import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINT_SUFFIXES = (".safetensors", ".pt", ".pth", ".ckpt")
ALLOWED = ("posematcher/weights/", "train_runs/active/")
# folders a working tree holds that are not the project's (ignored by git: venvs, builds, datasets, runs)
_LOCAL = {".git", ".venv", "build", "data", "cache", "runs", "out", "posematcher_demo", "__pycache__",
          ".pytest_cache", ".hypothesis"}


def _files() -> list[str]:
    """The tracked files (git ls-files) or, outside a git checkout, every file but the local folders'."""
    try:
        out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
        return out.splitlines()
    except (OSError, subprocess.CalledProcessError):
        return [str(p.relative_to(ROOT)) for p in ROOT.rglob("*")
                if p.is_file() and not _LOCAL & set(p.relative_to(ROOT).parts)]


def test_no_checkpoint_outside_the_weights():
    bad = [f for f in _files() if f.endswith(CHECKPOINT_SUFFIXES) and not f.startswith(ALLOWED)]
    assert not bad, f"checkpoints outside {ALLOWED}: {bad}"
    active = [f for f in _files() if f.startswith("train_runs/active/") and f.endswith(CHECKPOINT_SUFFIXES)]
    assert len(active) <= 1, f"train_runs/active/ holds one resumable checkpoint at most: {active}"
