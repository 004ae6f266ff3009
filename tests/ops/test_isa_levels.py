"""The kernels at every instruction-set level this CPU runs: the loader's choice, and the kernel suite (tests/ops)
against each level's module in a process of its own (``POSEMATCHER_ISA``).  `make build` builds the levels in place
(``posematcher/_core_<level>*.so``), a wheel carries them."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from posematcher.ops import _core
from posematcher.ops.cpu import ISA_LEVELS, isa_levels

ROOT = Path(__file__).resolve().parents[2]
V3 = {"avx", "avx2", "bmi1", "bmi2", "f16c", "fma", "abm", "movbe", "xsave"}


def test_isa_levels_from_flags():
    assert isa_levels(frozenset()) == ("baseline",)
    assert isa_levels(frozenset(V3)) == ("avx2", "baseline")
    assert isa_levels(frozenset(V3 - {"fma"})) == ("baseline",)          # AVX2 without FMA is not x86-64-v3
    v4 = V3 | {"avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl"}
    assert isa_levels(frozenset(v4)) == ("avx512", "avx2", "baseline")
    assert isa_levels(frozenset(v4 - {"avx512vl"})) == ("avx2", "baseline")
    assert ISA_LEVELS[-1] == "baseline" and isa_levels()[-1] == "baseline"


def _python(code: str, **env) -> subprocess.CompletedProcess:
    e = {k: v for k, v in os.environ.items() if k not in ("POSEMATCHER_CORE", "POSEMATCHER_ISA",
                                                          "POSEMATCHER_DISABLE_CORE")}
    e.update(env, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=e, timeout=300)


@pytest.mark.parametrize("value, message", [("sse9", "expected one of"), ("avx512", "cannot run it")])
def test_forced_level_errors(value, message):
    if value == "avx512" and "avx512" in isa_levels():
        value, message = "none", "expected one of"                    # an AVX-512 CPU runs it: test the name
    r = _python("import posematcher.ops", POSEMATCHER_ISA=value)
    assert r.returncode != 0 and "POSEMATCHER_ISA" in r.stderr and message in r.stderr, r.stderr[-500:]


@pytest.mark.skipif(not _core.HAS_CORE, reason=f"posematcher._core not built: {_core.CORE_ERROR}")
@pytest.mark.parametrize("level", isa_levels())
def test_kernel_suite_at_level(level):
    r = _python("import posematcher.ops as o; print(o.CORE_ISA, o._core.core.__name__)", POSEMATCHER_ISA=level)
    assert r.returncode == 0, f"the {level} build does not load (make build builds every level): {r.stderr[-800:]}"
    assert r.stdout.split() == [level, f"posematcher._core_{level}"], r.stdout
    here = Path(__file__).name
    e = {k: v for k, v in os.environ.items() if k not in ("POSEMATCHER_CORE", "POSEMATCHER_DISABLE_CORE")}
    e.update(POSEMATCHER_ISA=level, POSEMATCHER_REQUIRE_CORE="1", PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:xdist", "-p", "no:cacheprovider",
                        str(ROOT / "tests" / "ops"), "--ignore", str(ROOT / "tests" / "ops" / here)],
                       capture_output=True, text=True, env=e, cwd=ROOT, timeout=900)
    tail = r.stdout[-1500:]
    assert r.returncode == 0, f"kernel suite at {level}:\n{tail}\n{r.stderr[-800:]}"
    assert " passed" in tail and "failed" not in tail, tail


def test_default_choice_is_the_best_runnable():
    r = _python("import posematcher.ops as o; print(o.HAS_CORE, o.CORE_ISA)")
    has, isa = r.stdout.split()
    if has == "True":
        native = (ROOT / "posematcher").glob("_core.*.so")
        expected = "native" if any(native) else isa_levels()[0]
        assert isa == expected, (isa, expected)
