"""One version: pyproject.toml's, posematcher.__version__ and the newest CHANGELOG.md section agree."""
from __future__ import annotations

import re
from pathlib import Path

import posematcher

ROOT = Path(__file__).resolve().parents[1]


def test_versions_agree():
    pyproject = re.search(r'^version = "([^"]+)"', (ROOT / "pyproject.toml").read_text(), re.M).group(1)
    newest = re.search(r"^## \[([^\]]+)\]", (ROOT / "CHANGELOG.md").read_text(), re.M).group(1)
    assert pyproject == posematcher.__version__ == newest, (pyproject, posematcher.__version__, newest)
