"""Small one-shot benchmarks from any objects (the demo's): a thin re-export of
:func:`posematcher.data.generate.make_benchmark`, the one generator of reference + query BOP sets (``posematcher
make-benchmark hope`` is its HOPE preset), under its older name, with the demo's object
:func:`posematcher.data.procedural.textured_box`.

Example:
    >>> obj = textured_box()                                                               # doctest: +SKIP
    >>> make_synthetic_benchmark([obj], "demo_data", n_refs=60, n_queries=10, size=(320, 240))   # doctest: +SKIP
"""
from __future__ import annotations

from ..data.generate import DETECTIONS_NAME
from ..data.generate import make_benchmark as make_synthetic_benchmark
from ..data.procedural import textured_box

__all__ = ["textured_box", "make_synthetic_benchmark", "DETECTIONS_NAME"]
