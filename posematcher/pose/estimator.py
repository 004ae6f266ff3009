"""One-shot pose estimation of a query image against an object :class:`~posematcher.pose.Template`.

:meth:`PoseEstimator.estimate` is the list of its stages (:data:`STAGES`; each a ``_stage_<name>`` method, a
dict in and out, timed by :func:`timed` into ``PoseResult.timings``, milliseconds):

1. ``hypotheses`` (timing ``crop``): box zoom-in (CDPN style, as in training): the square ``bbox`` (or the whole
   image) padded by ``crop_pad`` is resized to ``crop_size``, ``K`` updated to the crop; one rotated copy of the
   crop per query rotation of ``rotations``.
2. ``match`` (``model``, ``retrieval_pass1``): the network on the crops against the template: backbone,
   IO-Layers with pruning, coarse matches (fine-refined when the model has the 2D fine matcher and ``refine`` is
   ``"2d"``); with view retrieval a first pass ranks the candidates and the second matches their best views.
3. ``solve`` (``pnp``, ``refine``): per candidate :func:`solve_matches` (EPnP RANSAC + Levenberg-Marquardt,
   :func:`~posematcher.pose.solve_pnp`; shared with the SIFT baseline), then the 3D refinement
   (:meth:`PoseMatcher.refine`, centroid offset + zoom) of the PnP pose.
4. ``select`` (``roll_refine``, ``pnp``): the candidate with the most PnP inliers (ties: more matches), after the
   roll refinement's results joined them; merged with the runner-up when their poses agree.
5. ``calibrate``: the translation of the chosen pose times ``depth_calibration`` (the weights' calibration of
   their depth bias; 1 = off).

With several in-plane ``rotations`` (hypotheses of the query's roll relative to the reference views), the stages
``match`` and ``solve`` run once per hypothesis on the crop rotated about its centre -- the view of the camera
rolled about its optical axis (:func:`~posematcher.data.geometry.inplane_rotation`), so the pose of each is exact
-- and the hypothesis with the most PnP inliers wins (ties: more matches); its pose is rolled back to the query
camera. The template's object cache is shared by all hypotheses. A template with rotated copies of its reference
crops (``Template.rotations``) adds the template's roll to each hypothesis: with view retrieval a second-pass
candidate is a (query rotation, roll) pair, and its second pass matches that roll's best views.

The settings are an :class:`~posematcher.pose.config.EstimatorConfig`: its defaults, then those recorded with the
weights (the settings the run was validated with), then the keywords given (:meth:`EstimatorConfig.for_model`).

Fewer than 4 matches or a failed PnP give ``R = t = None`` and a ``reason``; never an exception (bad *inputs*,
e.g. a wrong image shape, are ValueErrors).  The C++ kernels are used by default (``use_kernels=True``).

Example:
    >>> tpl = Template.load("obj1.safetensors")                                 # doctest: +SKIP
    >>> est = PoseEstimator(tpl)                                                # doctest: +SKIP
    >>> res = est.estimate(rgb, K, bbox=[x, y, w, h])                           # doctest: +SKIP
    >>> res.R, res.t, res.score, res.n_matches, res.reason                      # doctest: +SKIP
"""
from __future__ import annotations

import dataclasses
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import torch

from ..data.geometry import apply_affine, check_K, residual_roll_deg
from ..data.three_view import crop_view, dzi_box, roll_crop
from ..ops.cpu import PRECISIONS, resolve_precision
from .config import REFINE_MODES, EstimatorConfig
from .pnp import MIN_MATCHES, solve_pnp
from .template import Template
from .views import check_rgb

__all__ = ["PoseResult", "EstimatorConfig", "PoseEstimator", "REFINE_MODES", "PRECISIONS", "STAGES", "check_bbox",
           "zoom_crop", "solve_matches", "timed"]


@dataclass(frozen=True, eq=False)
class PoseResult:
    """The outcome of one estimate.

    Attributes:
        R, t: object-to-camera rotation ``[3, 3]`` and translation ``[3]`` (mm), or None with ``reason``.
        score: PnP inlier ratio in [0, 1] (0 without a pose).
        n_matches: the network's 2D-3D matches.
        matches: ``kpts2d [K, 2]`` (full-image pixels), ``pts3d [K, 3]`` (object frame, mm), ``conf [K]``,
            ``inliers [K]`` bool, ``template_idx [K]`` (-1 where not a template point, e.g. SIFT).
        timings: milliseconds per stage (``crop``, ``model``, ``pnp``, ``refine``, ``total``; with view retrieval
            also ``retrieval_pass1``, the first passes, part of ``model``; with ``roll_refine``, ``roll_refine``).
        reason: None on success, else why there is no pose.
        R_init, t_init: the pose before 3D refinement and the ``depth_calibration`` correction (equal to ``R, t`` when
            both are off).
        rotation_deg: the in-plane rotation hypothesis that gave the pose (degrees; 0 with one hypothesis).
        bbox: the box ``[x, y, w, h]`` the pose was estimated in (the one given, or the one the localisation found
            and re-framed without a box; None when the object was not found).
        candidates: every (rotation, roll) candidate that reached PnP, best first (the order that chose the pose):
            dicts ``{"R" [3, 3] or None, "t" [3] or None, "n_inliers", "n_matches", "rotation_deg"}``, the PnP
            poses before the candidate merge and the ``depth_calibration`` (empty for SIFT).
    """
    R: np.ndarray | None
    t: np.ndarray | None
    score: float
    n_matches: int
    matches: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    reason: str | None = None
    R_init: np.ndarray | None = None
    t_init: np.ndarray | None = None
    rotation_deg: float = 0.0
    candidates: tuple = ()
    bbox: tuple | None = None

    @property
    def ok(self) -> bool:
        return self.R is not None

    @property
    def n_inliers(self) -> int:
        """PnP inliers among ``matches`` (0 without an inlier mask)."""
        inl = self.matches.get("inliers")
        return 0 if inl is None else int(np.count_nonzero(inl))


def check_bbox(bbox: object, image_hw: tuple[int, int]) -> tuple[float, float, float, float]:
    """A BOP box ``[x, y, w, h]`` (pixels; w, h > 0), or the whole image for None."""
    H, W = image_hw
    if bbox is None:
        return 0.0, 0.0, float(W), float(H)
    try:
        b = np.asarray(bbox, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise TypeError(f"bbox: expected [x, y, w, h] numbers (or \"image\", or None to find the object), got "
                        f"{bbox!r}") from None
    if b.shape != (4,) or not np.isfinite(b).all() or b[2] <= 0 or b[3] <= 0:
        raise ValueError(f"bbox: expected [x, y, w, h] with w, h > 0 (BOP convention, pixels), got {bbox!r}")
    return float(b[0]), float(b[1]), float(b[2]), float(b[3])


def zoom_crop(rgb: np.ndarray, K: np.ndarray, bbox, size: int, pad: float):
    """Box zoom-in: ``(crop uint8 [size, size, 3], K_crop [3, 3], A [2, 3] image -> crop pixels)``."""
    box = dzi_box(check_bbox(bbox, rgb.shape[:2]), (size, size), None, pad=pad)
    return crop_view(rgb, K, box, (size, size))


STAGES = ("hypotheses", "match", "solve", "select", "calibrate")   # PoseEstimator.estimate, in order


@contextmanager
def timed(timings: dict[str, float], key: str):
    """Adds the milliseconds the ``with`` block takes to ``timings[key]``: the one way a stage times itself."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        timings[key] = timings.get(key, 0.0) + (time.perf_counter() - t0) * 1e3


def _crop_tensor(crop: np.ndarray) -> torch.Tensor:
    """A uint8 ``[S, S, 3]`` crop as the network's float ``[1, 3, S, S]`` image in [0, 1]."""
    return torch.from_numpy(crop).permute(2, 0, 1)[None].float().div_(255.0)


def _failure(reason: str, n: int, matches: dict, timings: dict) -> PoseResult:
    return PoseResult(None, None, 0.0, n, matches, timings, reason)


def _rank(res: PoseResult) -> tuple[int, int]:
    """Order of rotation hypotheses: a pose before none, then PnP inliers, then matches."""
    return (int(res.ok), res.n_inliers if res.ok else -1, res.n_matches)


def poses_agree(R_a, t_a, R_b, t_b, max_deg: float, max_trans: float) -> bool:
    """Whether pose b agrees with pose a: rotations less than ``max_deg`` degrees apart and translations less than
    ``max_trans`` times ``|t_a|`` apart (the candidate merge's test)."""
    from ..data.geometry import rotation_angle_deg

    t_a, t_b = np.asarray(t_a, np.float64).reshape(3), np.asarray(t_b, np.float64).reshape(3)
    return bool(rotation_angle_deg(np.asarray(R_a, np.float64), np.asarray(R_b, np.float64)) < max_deg and
                np.linalg.norm(t_b - t_a) < max_trans * np.linalg.norm(t_a))


def _candidate(res: PoseResult) -> dict:
    """A candidate's entry in ``PoseResult.candidates``."""
    return {"R": None if res.R is None else np.asarray(res.R, np.float64).copy(),
            "t": None if res.t is None else np.asarray(res.t, np.float64).copy(),
            "n_inliers": res.n_inliers if res.ok else 0,
            "n_matches": int(res.n_matches), "rotation_deg": float(res.rotation_deg)}


def _roll_back(res: PoseResult, Rz: np.ndarray, deg: float) -> PoseResult:
    """A result in the camera rolled by ``Rz`` (``x_rolled = Rz x_cam``) expressed in the query camera."""
    def back(R, t):
        return (None, None) if R is None else (Rz.T @ R, Rz.T @ t)

    R, t = back(res.R, res.t)
    R0, t0 = back(res.R_init, res.t_init)
    return dataclasses.replace(res, R=R, t=t, R_init=R0, t_init=t0, rotation_deg=deg)


def solve_matches(kp_crop: np.ndarray, pts3d: np.ndarray, conf: np.ndarray, K_crop: np.ndarray, A: np.ndarray,
                  template_idx: np.ndarray, cfg, timings: dict[str, float]) -> PoseResult:
    """The solve stage shared by :class:`PoseEstimator` and the SIFT baseline: 2D-3D matches (``kp_crop [N, 2]``
    crop pixels, ``pts3d [N, 3]`` mm, ``conf [N]``, ``template_idx [N]``; ``K_crop``, ``A [2, 3]`` image -> crop
    pixels) -> :func:`~posematcher.pose.solve_pnp` with ``cfg``'s ``reproj_px``, ``ransac_iters``,
    ``ransac_confidence``, ``seed`` and ``robust_px`` (0 where ``cfg`` has none) -> a :class:`PoseResult` in the
    camera ``K_crop`` describes (its ``matches["kpts2d"]`` in image pixels), or a failure with its reason (fewer
    than :data:`~posematcher.pose.pnp.MIN_MATCHES` matches, no PnP consensus).  ``timings["pnp"]`` is set."""
    import cv2

    Ai = cv2.invertAffineTransform(np.asarray(A, np.float64))
    n = len(kp_crop)
    matches = {"kpts2d": apply_affine(Ai, kp_crop) if n else np.zeros((0, 2)), "pts3d": pts3d, "conf": conf,
               "inliers": np.zeros(n, bool), "template_idx": template_idx}
    if n < MIN_MATCHES:
        timings.setdefault("pnp", 0.0)
        return _failure(f"only {n} matches (PnP needs >= {MIN_MATCHES})", n, matches, timings)
    timings["pnp"] = 0.0
    with timed(timings, "pnp"):
        p = solve_pnp(kp_crop, pts3d, K_crop, cfg.reproj_px, cfg.ransac_iters, cfg.ransac_confidence, seed=cfg.seed,
                      robust_px=getattr(cfg, "robust_px", 0.0))
    matches["inliers"] = p.inliers
    if not p.ok:
        return _failure(p.reason, n, matches, timings)
    return PoseResult(p.R, p.t, float(p.inliers.sum()) / float(n), n, matches, timings, None, p.R, p.t)


class PoseEstimator:
    """Estimates an object's pose in query images from its :class:`Template`.

    Args:
        template: the object's template (a :class:`Template` or a path to its file).
        weights: the network's weights (:mod:`posematcher.pose.weights`: None = the shipped weights, else a
            seeded random initialisation with a notice; ``"random"``; a safetensors path).  Must be the
            weights the template was built with (ValueError otherwise).
        use_kernels: the C++ kernel path (default) or the pure-torch references.
        model: an already built :class:`PoseMatcher` (skips ``weights``; its backbone must match the template's;
            its ``use_kernels`` is set to ``use_kernels``).
        config: an :class:`EstimatorConfig`; by default the settings recorded with the weights
            (:meth:`EstimatorConfig.for_model`).  Keywords change fields of either, e.g. ``crop_size=192``.
        overrides: network config changes on top of the weights file's (random weights: the template's; the
            inference fields, e.g. the match threshold, thus come from the file, not from the template), e.g. ``{"transformer": {"prune_keep":
            (0.3, 0.3)}}`` (pruning ablation) or ``{"fine": {"enabled": True}}`` (2D refinement).
    """

    def __init__(self, template: Template | str | Path, weights: str | Path | None = None, use_kernels: bool = True,
                 *, model=None, config: EstimatorConfig | None = None,
                 overrides: Mapping[str, Mapping[str, Any]] | None = None, **config_kw) -> None:
        from ..model import PoseMatcher
        from .weights import load_model, resolve_weights

        if isinstance(template, (str, Path)):
            template = Template.load(template)
        if not isinstance(template, Template):
            raise TypeError(f"template: expected a Template or a path to one, got {type(template).__name__}")
        if config is not None and not isinstance(config, EstimatorConfig):
            raise TypeError(f"config: expected an EstimatorConfig, got {type(config).__name__}")
        self.template = template
        tcfg = template.model_config
        if model is None:
            # a weights file gives the network config (its inference fields, e.g. the match threshold, as
            # recorded with it); random weights take the template's
            path = resolve_weights(weights)
            model, wid = load_model(path if path is not None else "random", use_kernels=use_kernels,
                                    config=None if path is not None else tcfg, overrides=overrides)
            if template.weights_id and wid != template.weights_id:
                raise ValueError(f"weights: the template was built with weights {template.weights_id!r}, but this "
                                 f"estimator loads {wid!r}; rebuild the template with the same weights")
            self.weights_id = wid
        else:
            if not isinstance(model, PoseMatcher):
                raise TypeError(f"model: expected a PoseMatcher, got {type(model).__name__}")
            if overrides:
                raise ValueError("overrides: give either a model or overrides, not both")
            model.use_kernels = bool(use_kernels)
            self.weights_id = "unnamed"
        config = EstimatorConfig.for_model(model, **config_kw) if config is None else \
            dataclasses.replace(config, **config_kw)
        self.config = config
        if model.config.backbone != tcfg.backbone:
            raise ValueError(f"model: its backbone {model.config.backbone} differs from the template's "
                             f"{tcfg.backbone}; the template's features come from another network")
        if config.refine == "2d" and model.fine_matcher is None:
            raise ValueError("refine: '2d' needs the 2D fine matcher (network config fine.enabled = True, e.g. "
                             "overrides={'fine': {'enabled': True}}; trained weights must have it)")
        if config.refine == "3d" and model.refiner is None:
            raise ValueError("refine: '3d' needs the 3D refiner (network config refiner.enabled = True)")
        if config.first_pass_layers >= len(model.layers):
            raise ValueError(f"first_pass_layers: expected 0 (the whole network) or fewer than the network's "
                             f"{len(model.layers)} IO-Layers, got {config.first_pass_layers}")
        self.model = model.eval()
        self._obj = template.to_batch()
        self._cache: dict | None = None
        self._sub: tuple | None = None          # (point indices, object batch, object cache) of the first pass

    @property
    def use_kernels(self) -> bool:
        return self.model.use_kernels

    # ---- the pipeline ------------------------------------------------------------------------------------
    def estimate(self, image, K, bbox=None) -> PoseResult:
        """Pose of the template's object in ``image`` (RGB uint8 ``[H, W, 3]``, float in [0, 1], or a torch
        ``[3, H, W]`` tensor) with intrinsics ``K [3, 3]`` inside ``bbox = [x, y, w, h]`` (``"image"``: the whole
        image is the box, an object that fills it); without a box (``None``) the object is found first (:meth:`localise`), then its pose is estimated in the box found and
        the box re-framed from that pose ``localise_rounds`` times (an object not found is a result with its
        reason, never an exception).

        In a box, the stages (:data:`STAGES`), each a method taking and returning a dict (the state so far, the
        keys it adds) and timing itself into ``state["timings"]`` through :func:`timed`:
        ``hypotheses`` (the crop and its rotated copies) -> ``match`` (the network: retrieval first pass,
        second passes) -> ``solve`` (PnP and 3D refinement per candidate) -> ``select`` (rank, roll refinement,
        merge) -> ``calibrate`` (the depth calibration)."""
        t_all = time.perf_counter()
        rgb, K = check_rgb(image), check_K(K)
        if isinstance(bbox, str) and bbox == "image":
            best = self._estimate_in(rgb, K, check_bbox(None, rgb.shape[:2]))
        elif bbox is not None:
            best = self._estimate_in(rgb, K, check_bbox(bbox, rgb.shape[:2]))
        else:
            best = self._estimate_whole_image(rgb, K)
        best.timings["total"] = (time.perf_counter() - t_all) * 1e3
        return best

    def _estimate_in(self, rgb: np.ndarray, K: np.ndarray, bbox: tuple) -> PoseResult:
        """The stages on the box ``bbox``; the result's timings are theirs (no ``total``)."""
        state: dict[str, Any] = {"rgb": rgb, "K": K, "bbox": bbox, "timings": {}}
        for name in STAGES:
            state.update(getattr(self, f"_stage_{name}")(state))
        best = dataclasses.replace(state["best"], bbox=tuple(float(v) for v in bbox))
        best.timings.clear()
        best.timings.update(state["timings"])
        best.timings["hypotheses"] = float(len(self.config.rotations))
        return best

    def _estimate_whole_image(self, rgb: np.ndarray, K: np.ndarray) -> PoseResult:
        """:meth:`localise`, the pose in its box, then ``localise_rounds`` re-framings (the box of the model
        projected with the last pose, the pose estimated again; a round whose pose fails keeps the last one).
        Timings: the final box's stages, ``localise`` and ``reframe`` (the earlier rounds)."""
        tm: dict[str, float] = {}
        with timed(tm, "localise"):
            loc = self.localise(rgb, K)
        if loc["bbox"] is None:
            return PoseResult(None, None, 0.0, 0, {}, tm, f"object not found: {loc['reason']}")
        t: dict[str, float] = {}
        with timed(t, "last"):
            res = self._estimate_in(rgb, K, loc["bbox"])
        tm["reframe"] = 0.0                  # the pose estimates before the final one
        for _ in range(self.config.localise_rounds):
            box = self.projected_box(res.R, res.t, K, rgb.shape[:2]) if res.ok else None
            if box is None:
                break
            t2: dict[str, float] = {}
            with timed(t2, "last"):
                nxt = self._estimate_in(rgb, K, box)
            if not nxt.ok:
                tm["reframe"] += t2["last"]
                break
            tm["reframe"] += t["last"]
            res, t = nxt, t2
        res.timings.update(tm)
        if not res.ok:                       # no pose in the box found: the object is not there, or not seen
            res = dataclasses.replace(res, reason=f"object not found: {res.reason} in the box the localisation "
                                                   f"gave ({loc['n_matches']} matches at threshold 0)")
        return res

    def localise(self, image, K) -> dict:
        """Finds the object in a whole image: ``{"bbox": [x, y, w, h] or None, "score", "n_matches", "reason"}``.

        The network matches the image (scaled so its longer side is at most ``localise_size``) against
        ``localise_points`` template points strided over every view and roll, at match threshold 0; the peak of
        the matches' confidence density (Gaussian, 2 cells) is the object's centre; PnP on the matches within
        ``localise_radius`` cells of it gives a pose whose projected model is the box (with fewer than 6 PnP
        inliers: a square of the radius around the peak).  ``score``: the share of the matches' confidence within
        the radius.  No match: ``bbox`` None and the reason."""
        import cv2

        rgb, K = check_rgb(image), check_K(K)
        cfg = self.config
        H, W = rgb.shape[:2]
        s = min(1.0, cfg.localise_size / max(H, W))
        w, h = max(8, int(W * s) // 8 * 8), max(8, int(H * s) // 8 * 8)
        img, Ks, A = crop_view(rgb, K, (0.0, 0.0, float(W), float(H)), (h, w))
        M = self.template.num_points
        sel = torch.linspace(0, M - 1, min(cfg.localise_points, M), dtype=torch.float64).round().long().unique()
        cm = getattr(self.model, "coarse_matcher", None)
        th = cm.threshold if cm is not None else None
        try:
            if cm is not None:
                cm.threshold = 0.0
            kp, pts, conf, _, _, tidx, _, _ = self._network(img, Ks, A, None, None, sel=sel)
        finally:
            if cm is not None:
                cm.threshold = th
        if len(kp) == 0 or not float(conf.sum()) > 0:
            return {"bbox": None, "score": 0.0, "n_matches": int(len(kp)), "reason": "no match in the image"}
        hc, wc = h // 8, w // 8
        dens = np.zeros((hc, wc))
        cell = np.clip((kp // 8).astype(int), 0, [wc - 1, hc - 1])
        np.add.at(dens, (cell[:, 1], cell[:, 0]), conf)
        dens = cv2.GaussianBlur(dens, (0, 0), 2.0)
        py, px = np.unravel_index(int(np.argmax(dens)), dens.shape)
        c = np.array([px * 8 + 3.5, py * 8 + 3.5])
        near = np.linalg.norm(kp - c, axis=1) < cfg.localise_radius * 8
        score = float(conf[near].sum() / conf.sum())
        res = solve_matches(kp[near], pts[near], conf[near], Ks, A, tidx[near], cfg, {})
        box = self.projected_box(res.R, res.t, K, (H, W)) if res.ok and res.n_inliers >= 6 else None
        if box is None:                      # a square of the radius around the peak, in image pixels
            ci = apply_affine(cv2.invertAffineTransform(A), c[None])[0]
            side = 2.0 * cfg.localise_radius * 8 / s
            box = (ci[0] - side / 2, ci[1] - side / 2, side, side)
        return {"bbox": [float(v) for v in box], "score": score, "n_matches": int(len(kp)), "reason": None}

    def projected_box(self, R, t, K, image_hw: tuple[int, int]) -> tuple | None:
        """The box ``[x, y, w, h]`` of the template's points projected with the pose ``(R, t)`` (their 1st to
        99th percentiles), clipped to the image ``(H, W)``; None when the pose is missing, the object is behind
        the camera or the box is under 4 pixels or outside the image."""
        if R is None or t is None:
            return None
        P = self.template.pts3d[:: max(1, self.template.num_points // 4096)].double().numpy()
        X = P @ np.asarray(R, np.float64).T + np.asarray(t, np.float64)
        if not (X[:, 2] > 1e-6).all():
            return None
        uv = X @ np.asarray(K, np.float64).T
        uv = uv[:, :2] / uv[:, 2:]
        H, W = image_hw
        x0, y0 = np.clip(np.percentile(uv, 1, 0), 0, [W, H])
        x1, y1 = np.clip(np.percentile(uv, 99, 0), 0, [W, H])
        if x1 - x0 < 4 or y1 - y0 < 4:
            return None
        return (float(x0), float(y0), float(x1 - x0), float(y1 - y0))

    def _stage_hypotheses(self, s: dict) -> dict:
        """``rgb``, ``K``, ``bbox`` -> ``Kc`` (the crop's intrinsics), ``A [2, 3]`` (image -> crop pixels),
        ``hyps``: per query rotation ``(degrees, crop uint8 [S, S, 3], K_crop, A, Rz [3, 3] or None)``."""
        _, Kc, A, hyps = self._hypotheses(s["rgb"], s["K"], s["bbox"], s["timings"])
        return {"Kc": Kc, "A": A, "hyps": hyps}

    def _stage_match(self, s: dict) -> dict:
        """``hyps`` -> ``jobs`` (the second pass's candidates: ``(hypothesis index, template roll or None)``),
        ``nets`` (per job the network's matches: the arguments of :meth:`_pose`), ``scores`` (per hypothesis the
        first pass's :meth:`view_scores`, or None without ranking).  Timings ``model``, ``retrieval_pass1``."""
        hyps, tm = s["hyps"], s["timings"]
        first: list = [None] * len(hyps)
        scores: list | None = None
        jobs: list[tuple[int, int | None]] = [(j, None) for j in range(len(hyps))]
        if self._ranks_candidates(len(hyps)):
            with timed(tm, "retrieval_pass1"):
                first, scores, ranked = self._retrieve(hyps)
            tm["model"] = tm["retrieval_pass1"]                     # pass 1 is network time too
            jobs = sorted((j, r) for _, j, r in ranked)
        nets = [self._network(hyps[j][1], hyps[j][2], hyps[j][3], first[j], roll) for j, roll in jobs]
        return {"jobs": jobs, "nets": nets, "scores": scores}

    def _stage_solve(self, s: dict) -> dict:
        """``nets``, ``jobs``, ``hyps`` -> ``results``: per job its :class:`PoseResult` in the query camera (PnP, 3D
        refinement).  Side by side on the torch threads without the 3D refinement (OpenCV and NumPy release the
        GIL; each PnP seeds its own thread's RNG, so the results are those of a sequential run).  Timings
        ``pnp`` (the stage's wall time when parallel), ``refine``, and each candidate's network time."""
        nets, tm = s["nets"], s["timings"]
        workers = 1 if self.config.refine == "3d" else min(len(nets), torch.get_num_threads())
        wall: dict[str, float] = {}
        with timed(wall, "pnp"):
            if workers > 1:
                with ThreadPoolExecutor(workers) as ex:
                    poses = list(ex.map(lambda a: self._pose(*a), nets))
            else:
                poses = [self._pose(*a) for a in nets]
        results = []
        for (j, _), res in zip(s["jobs"], poses):
            deg, _, _, _, Rz = s["hyps"][j]
            if Rz is not None:
                res = _roll_back(res, Rz, deg)
            for key, v in res.timings.items():
                tm[key] = tm.get(key, 0.0) + v
            results.append(res)
        if workers > 1:
            tm["pnp"] = wall["pnp"]         # the stage's wall time, not the sum of its parallel calls
        return {"results": results}

    def _stage_select(self, s: dict) -> dict:
        """``results`` (and ``jobs``, ``scores``) -> ``best``: the candidate with a pose, the most PnP inliers,
        then the most matches (stable: the first wins), after the roll refinement's results joined them
        (``roll_refine``) and merged with the runner-up when their poses agree (``merge_deg``); its
        ``candidates`` list every candidate best first.  Timings ``roll_refine``, ``pnp`` (the merge's PnP)."""
        cfg, tm = self.config, s["timings"]
        results, jobs = list(s["results"]), list(s["jobs"])
        order = sorted(range(len(results)), key=lambda i: _rank(results[i]), reverse=True)
        if cfg.roll_refine and self._retrieval and self._n_rolls > 1 and results[order[0]].ok:
            with timed(tm, "roll_refine"):
                j, roll = jobs[order[0]]
                extra = self._roll_refined(s["rgb"], s["Kc"], s["A"], s["scores"][j], roll, results[order[0]])
            if extra:
                results += extra
                jobs += [(j, roll)] * len(extra)
                order = sorted(range(len(results)), key=lambda i: _rank(results[i]), reverse=True)
        best = dataclasses.replace(results[order[0]], candidates=tuple(_candidate(results[i]) for i in order))
        if len(order) > 1 and cfg.merge_deg > 0 and cfg.refine != "3d":
            with timed(tm, "pnp"):
                A = s["A"]
                best = self._merge(best, results[order[1]], s["K"], float(np.sqrt(abs(np.linalg.det(A[:, :2])))))
        return {"best": best}

    def _stage_calibrate(self, s: dict) -> dict:
        """``best`` -> ``best`` with its translation times ``depth_calibration`` (``R_init, t_init`` stay)."""
        return {"best": self._calibrated(s["best"])}

    def retrieve(self, image, K, bbox=None) -> list[dict]:
        """The retrieval stage alone: the candidates that :meth:`estimate` sends on to the second pass, best
        first, as dicts ``{"score", "rotation_deg" (the query rotation), "roll" (the template roll index, None
        without rotated copies), "views" (int64 [k]: the template views of the second pass)}``.  Empty when the
        estimator does not rank candidates (no view retrieval, or one query rotation without rotated copies and
        no ``rotation_candidates`` limit)."""
        rgb = check_rgb(image)
        _, _, _, hyps = self._hypotheses(rgb, check_K(K), bbox, {})
        if not self._ranks_candidates(len(hyps)):
            return []
        _, scores, ranked = self._retrieve(hyps)
        k = self.config.retrieval_views
        return [{"score": float(sc), "rotation_deg": hyps[j][0], "roll": r,
                 "views": self._top_views(scores[j], k, r)[1]} for sc, j, r in ranked]

    def _hypotheses(self, rgb: np.ndarray, K: np.ndarray, bbox, tm: dict) -> tuple:
        """``(crop, K_crop, A, hyps)``: the box zoom-in and, per query rotation of ``rotations``, ``(degrees, crop,
        K_crop, image -> crop affine, Rz or None)`` (adds the ``crop`` time to ``tm``)."""
        cfg = self.config
        S = cfg.crop_size
        hyps = []
        with timed(tm, "crop"):
            crop, Kc, A = zoom_crop(rgb, K, bbox, S, cfg.crop_pad)
            for deg in cfg.rotations:
                if float(deg) % 360.0 == 0.0:
                    hyps.append((0.0, crop, Kc, A, None))
                else:
                    crop_r, Kr, Arot, Rz = roll_crop(rgb, Kc, A, float(deg), (S, S))
                    hyps.append((float(deg), crop_r, Kr, Arot, Rz))
        return crop, Kc, A, hyps

    def _n_candidates(self, n_hyps: int) -> int:
        n_pairs = n_hyps * self._n_rolls
        return n_pairs if self.config.rotation_candidates == 0 else min(self.config.rotation_candidates, n_pairs)

    def _ranks_candidates(self, n_hyps: int) -> bool:
        """Whether a first pass ranks (query rotation, roll) candidates before the second pass."""
        return self._retrieval and (self._n_candidates(n_hyps) < n_hyps or self._n_rolls > 1)

    def _retrieve(self, hyps: list) -> tuple[list, list, list]:
        """The first pass of every hypothesis and the ``n`` best (query rotation, roll) candidates by retrieval
        score (the summed score of the ``retrieval_views`` best views of one roll; ``rotation_candidates``):
        ``(first passes, their view_scores, [(score, hypothesis index, roll), ...] best first)``."""
        k = self.config.retrieval_views
        first, scores, cands = [], [], []
        for j, h in enumerate(hyps):
            first.append(self._first_pass(h[1]))
            scores.append(self.view_scores(first[j]))
            cands += [(score, j, r) for score, r in self.roll_scores(scores[j], k)]
        order = np.argsort(-np.asarray([c[0] for c in cands]), kind="stable")[:self._n_candidates(len(hyps))]
        return first, scores, [cands[i] for i in order.tolist()]

    def _roll_refined(self, rgb: np.ndarray, Kc: np.ndarray, A: np.ndarray, scores: torch.Tensor,
                      roll: int | None, res: PoseResult) -> list[PoseResult]:
        """``roll_refine``: the second pass, PnP and refinement again on the query crop (``K_crop``, image -> crop
        ``A``) rolled by the residual roll between ``res`` (a pose in the query camera) and the best reference view
        of ``roll`` by its first pass's :meth:`view_scores` ``scores``, plus each offset, against the same views
        (the ``retrieval_views`` best of that roll); none when the residual is under 1 degree.  The results are in
        the query camera, their ``rotation_deg`` the roll applied."""
        S = self.config.crop_size
        top = self._top_views(scores, self.config.retrieval_views, roll)[1]       # best first
        deg = residual_roll_deg(self.template.view_R[int(top[0])].double().numpy(), res.R)
        if abs(deg) < 1.0:
            return []
        sel = self._view_points(top)
        out = []
        for off in self.config.roll_refine:
            crop_r, Kr, Ar, Rz = roll_crop(rgb, Kc, A, deg + off, (S, S))
            out.append(_roll_back(self._pose(*self._network(crop_r, Kr, Ar, None, roll, sel=sel)), Rz, deg + off))
        return out

    def _merge(self, best: PoseResult, other: PoseResult, K: np.ndarray, scale: float) -> PoseResult:
        """``best`` or, when ``other``'s pose agrees with it (``merge_deg``, ``merge_trans``), the PnP pose of the
        union of their inliers, in image pixels (thresholds: the crop's over ``scale``, crop pixels per image pixel),
        if it has at least as many inliers (of the pooled set) as ``best`` had.  The merged result's ``matches`` are
        the pooled inliers (with the new PnP's inlier mask), ``n_matches`` both candidates' matches and ``score``
        the inliers over them.  A point seen by both candidates (two rolls of one crop) counts twice."""
        cfg = self.config
        if not (best.ok and other.ok) or not poses_agree(best.R, best.t, other.R, other.t, cfg.merge_deg,
                                                         cfg.merge_trans):
            return best
        mb, mo = best.matches, other.matches
        ib, io = np.asarray(mb["inliers"], bool), np.asarray(mo["inliers"], bool)
        cat = {k: np.concatenate([np.asarray(mb[k])[ib], np.asarray(mo[k])[io]])
               for k in ("kpts2d", "pts3d", "conf", "template_idx")}
        p = solve_pnp(cat["kpts2d"], cat["pts3d"], K, cfg.reproj_px / scale, cfg.ransac_iters, cfg.ransac_confidence,
                      seed=cfg.seed, robust_px=cfg.robust_px / scale)
        if not p.ok or int(p.inliers.sum()) < int(ib.sum()):
            return best
        n = best.n_matches + other.n_matches        # the network's matches of both candidates
        return dataclasses.replace(best, R=p.R, t=p.t, score=float(p.inliers.sum()) / max(n, 1), n_matches=n,
                                   matches={**cat, "inliers": p.inliers}, R_init=p.R, t_init=p.t)

    def _first_pass(self, crop: np.ndarray) -> dict:
        """The network on ``crop`` against the template's first-pass points (the whole template, or the
        ``first_pass_points`` subset with view retrieval; with retrieval and ``first_pass_layers``, stopped after
        that many IO-Layers: no matches then, only what :meth:`view_scores` and the second pass need);
        ``pred["point_idx"]``: the template indices of the points it ran on (absent for the whole template)."""
        x = _crop_tensor(crop)
        sub = self._first_pass_subset()
        cfg = self.config
        kw = {}
        if cfg.first_pass_layers and self._retrieval:
            kw["layers"] = cfg.first_pass_layers       # the first pass only ranks the views: stop early
        with torch.inference_mode(), self._autocast():
            if sub is None:
                return self.model({"image": x, **self._obj, **self._object_cache()}, **kw)
            idx, obj, cache = sub
            pred = self.model({"image": x, **obj, **cache}, **kw)
        pred["point_idx"] = idx
        return pred

    def _first_pass_subset(self) -> tuple | None:
        """``(idx, object batch, {"obj_cache": ...} or {})`` of the strided first-pass subset, or None for the
        whole template (no retrieval, ``first_pass_points`` 0 or >= the template's points)."""
        cfg = self.config
        M = self.template.num_points
        if not (self._retrieval and 0 < cfg.first_pass_points < M):
            return None
        use_cache = self._caching()
        if self._sub is None or bool(self._sub[2]) != use_cache or (
                use_cache and not self.model.cache_is_current(self._sub[2]["obj_cache"])):
            idx = torch.linspace(0, M - 1, cfg.first_pass_points, dtype=torch.float64).round().long().unique()
            obj = {k: v[:, idx] for k, v in self._obj.items()}
            cache = {}
            if use_cache:
                with torch.inference_mode(), self._autocast():
                    cache = {"obj_cache": self.model.encode_object(obj)}
            self._sub = (idx, obj, cache)
        return self._sub

    def _network(self, crop: np.ndarray, Kc: np.ndarray, A: np.ndarray, pred1: dict | None = None,
                 roll: int | None = None, sel: torch.Tensor | None = None) -> tuple:
        """The network on one query crop (uint8 ``[S, S, 3]``, its ``K_crop``, image -> crop affine ``A``;
        ``pred1``: its first pass when already run; ``roll``: retrieve the views of this template roll only; ``sel``:
        the template points of a second pass given, no first pass):
        the arguments of :meth:`_pose` (matches in crop pixels, their 3D points, confidences and template indices,
        ``Kc``, ``A``, the timings so far and, for the 3D refinement, the network's output), whose pose is that of
        the camera ``K_crop`` describes."""
        cfg = self.config
        tm: dict[str, float] = {}
        with timed(tm, "model"):
            tidx, kp_c, pts, conf, pred = self._network_matches(crop, pred1, roll, sel, tm)
        return kp_c, pts, conf, Kc, A, tidx, tm, pred if cfg.refine == "3d" else None

    def _network_matches(self, crop, pred1, roll, sel, tm) -> tuple:
        """:meth:`_network`'s work: ``(template indices, keypoints [N, 2] crop pixels, 3D points, confidences, the
        network's output)``; the first pass's time in ``tm["retrieval_pass1"]`` with view retrieval."""
        cfg = self.config
        feats = None
        if sel is None:
            first: dict[str, float] = {}
            with timed(first, "retrieval_pass1"):
                pred = self._first_pass(crop) if pred1 is None else pred1
            if self._retrieval:
                tm.update(first)
                sel = self.retrieve_points(pred, cfg.retrieval_views, roll)
                feats = pred.get("backbone_feats")        # the crop's backbone output from pass 1
        if sel is not None:
            data = {"image": _crop_tensor(crop), **{k: v[:, sel] for k, v in self._obj.items()}}
            if feats is not None:
                data["image_feats"] = feats
            with torch.inference_mode(), self._autocast():
                pred = self.model(data)
        use_fine = cfg.refine == "2d"
        kp_t = pred["match_kpts2d"] if use_fine else pred["match_kpts2d_c"]
        if cfg.subcell_temperature and not use_fine and kp_t.shape[0]:
            from ..model import coarse_expectation

            hc, wc = pred["hw_c"]
            cm = self.model.coarse_matcher
            kp_t = coarse_expectation(pred["feat_c_i"][0], (hc, wc), crop.shape[0] // hc, pred["match_idx_i"],
                                      pred["feat_c_o"][pred["match_batch"], pred["match_idx_kept"]],
                                      cfg.subcell_temperature, cm.scale)
        if cfg.corr_window and kp_t.shape[0]:
            from ..model import correlation_refine

            kp_t, _ = correlation_refine(pred["feat_f"], pred["image_size"], kp_t,
                                         pred["obj_feat_f"][pred["match_batch"], pred["match_idx_o"]],
                                         cfg.corr_window, 1.0, cfg.corr_temperature)
        kp_c = kp_t.float().numpy().astype(np.float64)
        pts = pred["match_pts3d"].float().numpy().astype(np.float64)
        conf = pred["match_conf"].float().numpy().astype(np.float64)
        tidx = pred["match_idx_o"]
        tidx = (tidx if sel is None else sel[tidx]).numpy()
        return tidx, kp_c, pts, conf, pred

    def view_scores(self, pred: dict) -> torch.Tensor:
        """``[V]`` float: each reference view's summed ``obj_score`` over its points kept by the pruning (a
        forward's output on the template, or on its points ``pred["point_idx"]``; of a forward stopped early: the
        points its last layer ran on, with that layer's pruning score)."""
        kept = pred["kept_idx"][0]
        if "point_idx" in pred:
            kept = pred["point_idx"][kept]
        v = self.template.view_idx[kept]
        score = pred["obj_score"][0].float() * pred["kept_mask"][0].float()
        return torch.zeros(self.template.num_views).index_add_(0, v, score)

    def retrieve_points(self, pred: dict, k: int, roll: int | None = None) -> torch.Tensor:
        """int64 indices (ascending) of the template points of the ``k`` views with the best
        :meth:`view_scores` (``roll``: among the views of that rotated copy of the template only)."""
        return self._view_points(self._top_views(self.view_scores(pred), k, roll)[1])

    def _view_points(self, views: torch.Tensor) -> torch.Tensor:
        """int64 indices (ascending) of the template points of ``views``."""
        return torch.nonzero(torch.isin(self.template.view_idx, views)).flatten()

    def roll_scores(self, scores: torch.Tensor, k: int) -> list[tuple[float, int | None]]:
        """``(score, roll)`` of each candidate of one query rotation: the summed :meth:`view_scores` ``scores`` of
        the ``k`` best views of each roll of the template's rotated copies (one candidate, roll None, without
        copies); the estimator sends the best of them on to the second pass."""
        rolls = (None,) if self._n_rolls == 1 else range(self._n_rolls)
        return [(float(self._top_views(scores, k, r)[0].sum()), r) for r in rolls]

    def _top_views(self, scores: torch.Tensor, k: int, roll: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(scores, template view indices)`` of the ``k`` best of :meth:`view_scores` ``scores``: among every
        view (``roll`` None) or among the views of one roll of the template's rotated copies (view ``j`` is at
        roll ``j % n``; at most the number of source views)."""
        if roll is None:
            v = torch.topk(scores, k)
            return v.values, v.indices
        n = self._n_rolls
        if isinstance(roll, bool) or not isinstance(roll, (int, np.integer)) or not 0 <= roll < n:
            raise ValueError(f"roll: expected an index in [0, {n}) of the template's rotations, got {roll!r}")
        sr = scores.view(-1, n)[:, roll]
        v = torch.topk(sr, min(k, sr.shape[0]))
        return v.values, v.indices * n + roll

    @property
    def _retrieval(self) -> bool:
        """Whether the estimator runs two passes (``retrieval_views`` fewer than the template's views)."""
        return 0 < self.config.retrieval_views < self.template.num_views

    @property
    def _n_rolls(self) -> int:
        """The template's rotated copies (1: none); template view ``j`` is at roll ``j % n``."""
        return len(self.template.rotations)

    def _autocast(self):
        return torch.autocast("cpu", dtype=torch.bfloat16, enabled=resolve_precision(self.config.precision) == "bf16")

    def _caching(self) -> bool:
        """Whether the object side is cached (``cache_object``, a :class:`PoseMatcher` in eval mode)."""
        from ..model import PoseMatcher

        return bool(self.config.cache_object) and isinstance(self.model, PoseMatcher) and not self.model.training

    def _object_cache(self) -> dict:
        """``{"obj_cache": ...}`` for the model's forward (built on first use, rebuilt when the model or its
        weights changed), or ``{}`` when caching is off or the model is not a :class:`PoseMatcher`."""
        m = self.model
        if not self._caching():
            return {}
        if self._cache is None or not m.cache_is_current(self._cache):
            with torch.inference_mode(), self._autocast():
                self._cache = m.encode_object(self._obj)
        return {"obj_cache": self._cache}

    def pose_from_matches(self, kpts2d_crop, pts3d, conf, K_crop, A=None, template_idx=None) -> PoseResult:
        """The PnP + result stage on given 2D-3D matches (crop pixels, ``K_crop``; ``A`` maps image pixels to
        the crop, identity by default): what :meth:`estimate` runs after the network for one candidate (without
        3D refinement), the depth calibration included."""
        kp = np.asarray(kpts2d_crop, np.float64).reshape(-1, 2)
        X = np.asarray(pts3d, np.float64).reshape(-1, 3)
        c = np.asarray(conf, np.float64).reshape(-1)
        if not (len(kp) == len(X) == len(c)):
            raise ValueError(f"kpts2d_crop, pts3d, conf: expected the same N, got {len(kp)}, {len(X)}, {len(c)}")
        A = np.array([[1.0, 0, 0], [0, 1.0, 0]]) if A is None else np.asarray(A, np.float64)
        tidx = np.full(len(kp), -1, np.int64) if template_idx is None else np.asarray(template_idx, np.int64)
        tm: dict[str, float] = {}
        with timed(tm, "total"):
            res = self._calibrated(self._pose(kp, X, c, check_K(K_crop, "K_crop"), A, tidx, tm, None))
        return res

    def _calibrated(self, res: PoseResult) -> PoseResult:
        """``res`` with its translation times ``depth_calibration`` (the weights' depth calibration, the last
        step of a pose); ``R_init, t_init`` stay the pose before it."""
        s = float(self.config.depth_calibration)
        if not res.ok or s == 1.0:
            return res
        return dataclasses.replace(res, t=np.asarray(res.t, np.float64) * s)

    def _pose(self, kp, pts, conf, Kc, A, tidx, tm, pred) -> PoseResult:
        """:func:`solve_matches`, then the 3D refinement of its pose with the network's output ``pred`` (None:
        none)."""
        res = solve_matches(kp, pts, conf, Kc, A, tidx, self.config, tm)
        tm["refine"] = 0.0
        if res.ok:
            with timed(tm, "refine"):
                if pred is not None:
                    with torch.inference_mode(), self._autocast():
                        r = self.model.refine(pred, torch.from_numpy(Kc).float()[None],
                                              torch.from_numpy(res.R).float()[None],
                                              torch.from_numpy(res.t).float()[None])
                    t_ref = r["t_refined"][0].double().numpy()
                    # no valid re-projected match: the refiner's output is meaningless, keep the PnP pose
                    if bool(r["ref_valid"][0].any()) and np.isfinite(t_ref).all() and t_ref[2] > 0:
                        res = dataclasses.replace(res, t=t_ref)
        return res

    def estimate_batch(self, queries: Iterable[Mapping[str, Any] | Sequence], progress: bool = True,
                       desc: str = "estimate") -> list[PoseResult]:
        """:meth:`estimate` over ``queries`` (dicts ``{"image", "K", "bbox"?}`` or tuples ``(image, K[, bbox])``)
        with a progress bar."""
        from tqdm import tqdm

        qs = list(queries)
        out = []
        for q in tqdm(qs, desc=desc, unit="query", disable=not progress, dynamic_ncols=True):
            if isinstance(q, Mapping):
                out.append(self.estimate(q["image"], q["K"], q.get("bbox")))
            else:
                out.append(self.estimate(*q))
        return out
