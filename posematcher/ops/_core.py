"""Loader of the compiled extension ``posematcher._core``.

The package works without it (every op has a pure-torch reference); ``HAS_CORE`` says whether it loaded.
``POSEMATCHER_CORE=/path/to/_core*.so`` loads a specific build (for example the sanitizer build, see README).
``POSEMATCHER_DISABLE_CORE=1`` forces the torch fallbacks.
"""
from __future__ import annotations

import importlib
import importlib.util
import os
import sys
from types import ModuleType

__all__ = ["core", "HAS_CORE", "CORE_ERROR", "require_core"]


def _load() -> tuple[ModuleType | None, str | None]:
    if os.environ.get("POSEMATCHER_DISABLE_CORE", "") not in ("", "0"):
        return None, "disabled by POSEMATCHER_DISABLE_CORE"
    path = os.environ.get("POSEMATCHER_CORE")
    try:
        if path:
            spec = importlib.util.spec_from_file_location("posematcher._core", path)
            if spec is None or spec.loader is None:
                return None, f"POSEMATCHER_CORE={path!r} is not a loadable extension"
            mod = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(mod)
            sys.modules["posematcher._core"] = mod
            return mod, None
        return importlib.import_module("posematcher._core"), None
    except ImportError as exc:  # not built: torch fallbacks
        return None, str(exc)


core, CORE_ERROR = _load()
HAS_CORE: bool = core is not None


def require_core() -> ModuleType:
    """Returns the extension module or raises RuntimeError saying how to build it."""
    if core is None:
        raise RuntimeError(
            "posematcher._core is not available (" + str(CORE_ERROR) + "); build it with `make build` "
            "or `pip install .`, or use backend='torch'"
        )
    return core
