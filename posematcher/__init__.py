"""posematcher: one-shot 6D object pose estimation by deep feature matching (PoseMatcher, ICCV 2023).

Subpackages: ``ops`` (kernels with torch references and autograd), ``nn`` (drop-in modules),
``model`` (the network), ``data`` (objects, renderer, BOP I/O), ``pose`` (templates, the estimator, PnP, the
SIFT baseline), ``train``, ``eval``.  ``posematcher.Template``, ``posematcher.PoseEstimator`` and
``posematcher.PoseResult`` are imported lazily.  Importing posematcher sets no global torch flags.
"""

__version__ = "0.3.0"

_LAZY = {"Template": "pose", "PoseEstimator": "pose", "PoseResult": "pose", "build_template": "pose",
         "ReferenceViews": "pose", "SiftEstimator": "pose"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
