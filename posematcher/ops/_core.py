"""Loader of the compiled kernels.

The package works without them (every op has a pure-torch reference); ``HAS_CORE`` says whether they loaded and
``CORE_ISA`` which build runs: ``"native"`` (the in-place ``make build``, ``-march=native``), or one of the
instruction-set levels a wheel carries, ``"avx512"`` (x86-64-v4), ``"avx2"`` (x86-64-v3: AVX2 + FMA) and
``"baseline"`` (x86-64, SSE2), each its own module ``posematcher._core_<level>``.  By default the first of
``posematcher._core`` (native) and the levels best-first that this CPU runs (:func:`~posematcher.ops.cpu.isa_levels`)
is loaded.

Environment:
    ``POSEMATCHER_ISA=native|avx512|avx2|baseline`` loads that build (RuntimeError at import when it is not
    installed or this CPU cannot run it);
    ``POSEMATCHER_CORE=/path/to/_core*.so`` loads a specific file (for example the sanitizer build, see README);
    ``POSEMATCHER_DISABLE_CORE=1`` forces the torch fallbacks.

Example:
    >>> from posematcher.ops import CORE_ISA, HAS_CORE
    >>> CORE_ISA in ("native", "avx512", "avx2", "baseline") if HAS_CORE else CORE_ISA is None
    True
"""
from __future__ import annotations

import importlib
import importlib.util
import os
import sys
from pathlib import Path
from types import ModuleType

from .cpu import ISA_LEVELS, isa_levels

__all__ = ["core", "HAS_CORE", "CORE_ERROR", "CORE_ISA", "ISA_MODULES", "require_core"]

# The module of each build, in the default order of preference.
ISA_MODULES = {"native": "posematcher._core", **{lv: f"posematcher._core_{lv}" for lv in ISA_LEVELS}}


def _from_file(path: str) -> ModuleType:
    name = Path(path).name.split(".", 1)[0]            # _core, _core_avx2, ...: the name its init function has
    spec = importlib.util.spec_from_file_location(f"posematcher.{name}", path)
    if spec is None or spec.loader is None:
        raise ImportError(f"POSEMATCHER_CORE={path!r} is not a loadable extension")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    sys.modules[spec.name] = mod
    return mod


def _load() -> tuple[ModuleType | None, str | None]:
    if os.environ.get("POSEMATCHER_DISABLE_CORE", "") not in ("", "0"):
        return None, "disabled by POSEMATCHER_DISABLE_CORE"
    path = os.environ.get("POSEMATCHER_CORE")
    if path:
        try:
            return _from_file(path), None
        except ImportError as exc:
            return None, str(exc)
    runnable = ("native",) + isa_levels()
    forced = os.environ.get("POSEMATCHER_ISA", "")
    if forced:
        if forced not in ISA_MODULES:
            raise RuntimeError(f"POSEMATCHER_ISA: expected one of {sorted(ISA_MODULES)}, got {forced!r}")
        if forced not in runnable:
            raise RuntimeError(f"POSEMATCHER_ISA={forced}: this CPU cannot run it (it runs {', '.join(runnable)})")
        try:
            return importlib.import_module(ISA_MODULES[forced]), None
        except ImportError as exc:
            raise RuntimeError(f"POSEMATCHER_ISA={forced}: {ISA_MODULES[forced]} is not installed ({exc})") from None
    errors = []
    for level in runnable:                                 # native first, then the best level this CPU runs
        try:
            return importlib.import_module(ISA_MODULES[level]), None
        except ImportError as exc:
            errors.append(f"{level}: {exc}")
    return None, "; ".join(errors)


core, CORE_ERROR = _load()
HAS_CORE: bool = core is not None
CORE_ISA: str | None = getattr(core, "isa", "native") if core is not None else None


def require_core() -> ModuleType:
    """Returns the extension module or raises RuntimeError saying how to build it."""
    if core is None:
        raise RuntimeError(
            "posematcher._core is not available (" + str(CORE_ERROR) + "); build it with `make build` "
            "or `pip install .`, or use backend='torch'"
        )
    return core
