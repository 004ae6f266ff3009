"""Data: the object library, the offscreen renderer, BOP I/O, the three-view sampler and Dataset, and the
generators of the training cache and of the fixed HOPE benchmark. Depends on no model code.

Submodules are imported lazily (``from posematcher.data import Renderer`` imports only the renderer):

* :mod:`.objects` -- ``ObjectModel``, ``select``, ``discover``, ``load_object``, ``load_mesh``, the fixed split
* :mod:`.render` -- ``Renderer`` (moderngl / EGL), ``Light``, ``random_light``, ``BackgroundSampler``
* :mod:`.bop` -- ``BopWriter``, ``BopDataset``, ``load_detections``
* :mod:`.three_view` -- view sets, the (query, T+, T-) sampler, ground truth, augmentations, ``ThreeViewDataset``
* :mod:`.generate` -- ``render_training_set`` (``posematcher render``), ``make_benchmark`` (a one-shot benchmark
  of any objects) and its HOPE preset ``make_hope_benchmark`` (``posematcher make-benchmark hope``)
* :mod:`.geometry`, :mod:`.textures` -- camera/pose helpers, procedural textures
* :mod:`.procedural` -- ``textured_box``, a procedurally textured object needing no optional package (the demo's)
* :mod:`.pnp` -- ``solve_pnp`` (EPnP RANSAC + LM; the estimator's and validation's; ``posematcher.pose.pnp``)
"""
from __future__ import annotations

import importlib

_EXPORTS = {
    "ObjectModel": "objects", "ObjectRef": "objects", "MissingObjectSource": "objects", "select": "objects",
    "discover": "objects", "load_object": "objects", "load_mesh": "objects", "split_objects": "objects",
    "HOPE_OBJECTS": "objects", "SOURCES": "objects",
    "Renderer": "render", "RenderOutput": "render", "Light": "render", "random_light": "render",
    "BackgroundSampler": "render",
    "BopWriter": "bop", "BopDataset": "bop", "load_detections": "bop", "write_detections": "bop",
    "ThreeViewConfig": "three_view", "ThreeViewDataset": "three_view", "fibonacci_views": "three_view",
    "render_training_set": "generate", "make_benchmark": "generate", "make_hope_benchmark": "generate", "textured_box": "procedural",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
