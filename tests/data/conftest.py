"""Fixtures of the data tests: small procedural trimesh meshes only (no optional package is needed)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest


@pytest.fixture(scope="package")
def gl():
    """The EGL context. The render tests fail loudly (with the apt hint) when EGL is unavailable, never skip."""
    from posematcher.data.render import gl_context

    try:
        return gl_context()
    except RuntimeError as exc:
        pytest.fail(str(exc), pytrace=False)


@pytest.fixture(scope="package")
def cube():
    """A 100 mm cube with a procedural (triplanar) texture."""
    import trimesh

    from posematcher.data.objects import ObjectModel

    return ObjectModel.from_trimesh(trimesh.creation.box((100.0, 100.0, 100.0)), "test/cube")


@pytest.fixture(scope="package")
def mesh_files(tmp_path_factory) -> list[Path]:
    """Two small OBJ meshes in mm: a box and an icosphere (procedurally textured when loaded)."""
    import trimesh

    d = tmp_path_factory.mktemp("meshes")
    paths = []
    for name, m in (("box", trimesh.creation.box((80.0, 60.0, 40.0))),
                    ("ball", trimesh.creation.icosphere(subdivisions=2, radius=45.0))):
        p = d / f"{name}.obj"
        m.export(p)
        paths.append(p)
    return paths


@pytest.fixture(scope="package")
def small_cache(tmp_path_factory, mesh_files, gl) -> Path:
    """A tiny BOP train_pbr cache: 2 objects x 100 views at 128x128 (enough for T+ in [5, 25] degrees)."""
    from posematcher.data.generate import render_training_set
    from posematcher.data.objects import ObjectRef

    out = tmp_path_factory.mktemp("cache")
    refs = [ObjectRef(f"file/{p.stem}", "file", p, 1.0) for p in mesh_files]
    K = np.array([[150.0, 0.0, 63.5], [0.0, 150.0, 63.5], [0.0, 0.0, 1.0]])
    render_training_set(refs, out, views=100, size=(128, 128), K=K, span_px=(60.0, 100.0), seed=1,
                        rgb_ext=".png", progress=False)
    return out


@pytest.fixture(scope="package")
def textured_mesh_files(tmp_path_factory) -> list[Path]:
    """Two small UV-textured OBJ meshes in mm (stand-ins for the textured HOPE scans)."""
    import trimesh
    from PIL import Image

    paths = []
    rng = np.random.default_rng(0)
    for name, m in (("box", trimesh.creation.box((80.0, 60.0, 40.0))),
                    ("ball", trimesh.creation.icosphere(subdivisions=2, radius=45.0))):
        d = tmp_path_factory.mktemp(f"textured_{name}")
        img = Image.fromarray(rng.integers(0, 255, (32, 32, 3), dtype=np.uint8))
        m.visual = trimesh.visual.TextureVisuals(uv=rng.random((len(m.vertices), 2)), image=img)
        m.export(d / f"{name}.obj")
        paths.append(d / f"{name}.obj")
    return paths
