"""Evaluation: ``posematcher evaluate`` over BOP datasets (:func:`evaluate`), pose-error metrics and the
``summary.json`` schema (:mod:`.metrics`), tables / plots / BOP results (:mod:`.report`), the published results
tables (:mod:`.tables`), the retrieval stage's recall (:mod:`.retrieval`), visualisations (:mod:`.viz`), small
synthetic benchmarks (:mod:`.synthetic`) and diagnostics of evaluate runs and of the estimator
(:mod:`.diagnostics`, each ``python -m posematcher.eval.diagnostics.NAME``)."""
from .evaluate import METHODS, EvalConfig, evaluate
from .metrics import RATES, validate_summary

__all__ = ["evaluate", "EvalConfig", "METHODS", "RATES", "validate_summary"]
