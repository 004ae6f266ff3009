"""Diagnostics of evaluate runs and of the estimator, each a module runnable with ``python -m``:

* :mod:`.failure_modes` -- why an evaluate run's failures fail (translation along / across the ray, roll, out of
  plane): ``python -m posematcher.eval.diagnostics.failure_modes EVAL_DIR BOP_DIR``;
* :mod:`.depth_calibration_sweep` -- evaluate runs' successes with their translations scaled (the choice of
  ``EstimatorConfig.depth_calibration``);
* :mod:`.keypoint_bias` -- the estimator's inlier keypoints against the ground-truth projections of their points
  (the bias near the silhouette that the depth calibration corrects);
* :mod:`.candidate_ranking` -- the estimator's choice among its candidates against a support vote and an oracle.

Each has a ``main(argv=None) -> int`` (``--help``: its usage).  The package imports none of them, so that
``python -m`` runs each as ``__main__`` only.
"""
