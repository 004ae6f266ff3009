"""PnP RANSAC on 2D-3D correspondences: :func:`posematcher.data.pnp.solve_pnp`, which lives in ``data`` so that
training's validation uses the same solver as the estimator; this module keeps its public path."""
from ..data.pnp import MIN_MATCHES, PnPResult, solve_pnp

__all__ = ["PnPResult", "solve_pnp", "MIN_MATCHES"]
