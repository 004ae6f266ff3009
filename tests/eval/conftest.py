"""Fixtures of the evaluation tests: a tiny rendered two-object benchmark and tiny network weights."""
from __future__ import annotations

from pathlib import Path

import pytest

from tests.data.conftest import gl  # noqa: F401  (the EGL context fixture: fails loudly without EGL)
from tests.factories import textured_benchmark, tiny_pose_model


@pytest.fixture(scope="package")
def tiny_bop(tmp_path_factory, gl) -> Path:  # noqa: F811
    """Two procedurally textured boxes, 30 reference views and 6 queries each, 320x240 (BOP layout)."""
    out = tmp_path_factory.mktemp("bop")
    textured_benchmark(out)
    return out


@pytest.fixture(scope="package")
def tiny_weights(tmp_path_factory) -> Path:
    """A safetensors file of the tiny test network (its config is in the file: evaluate builds it)."""
    p = tmp_path_factory.mktemp("weights") / "tiny.safetensors"
    tiny_pose_model().save_weights(p)
    return p
