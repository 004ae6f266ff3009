"""The pipeline tests share the evaluation tests' fixtures (tiny rendered benchmark, tiny network weights)."""
from tests.eval.conftest import gl, tiny_bop, tiny_weights  # noqa: F401
