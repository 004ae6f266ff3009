import os

import pytest

from posematcher.ops import _core


def pytest_configure(config):
    # `make test` and `make asan-test` build the extension and set this: kernel tests must not silently skip.
    if os.environ.get("POSEMATCHER_REQUIRE_CORE", "") not in ("", "0") and not _core.HAS_CORE:
        raise pytest.UsageError(f"POSEMATCHER_REQUIRE_CORE is set but posematcher._core failed to load: {_core.CORE_ERROR}")


requires_core = pytest.mark.skipif(not _core.HAS_CORE, reason=f"posematcher._core not built: {_core.CORE_ERROR}")
