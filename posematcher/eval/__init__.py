"""Evaluation: ``posematcher evaluate`` over BOP datasets (:func:`evaluate`), pose-error metrics and the
``summary.json`` schema (:mod:`.metrics`), tables / plots / BOP results (:mod:`.report`), visualisations
(:mod:`.viz`) and small synthetic benchmarks (:mod:`.synthetic`)."""
from .evaluate import METHODS, EvalConfig, evaluate
from .metrics import RATES, validate_summary

__all__ = ["evaluate", "EvalConfig", "METHODS", "RATES", "validate_summary"]
