"""``posematcher evaluate``: one-shot pose estimation over a BOP dataset, per object and mean.

For each object: a template from the reference split (``--ref-split``, default ``train``: our ``make-benchmark``
references, or a BOP dataset's training images) -- or the SIFT index for ``--method sift`` -- then every query
of the evaluated split (``test_targets_bop19.json`` when present, else every annotated instance), cropped around
its box (the dataset's detections when ``dataset_info.json`` names them or ``--detections FILE`` is given,
else the ground-truth visible box).  Errors and rates: :mod:`posematcher.eval.metrics`, with the dataset's
``models_eval/`` meshes and diameters when it has them (as bop_toolkit), else ``models/``; outputs in ``out``:

* ``summary.json`` (fixed schema, :func:`~posematcher.eval.metrics.validate_summary`), ``results.md`` and
  ``results.csv`` (per object + mean), ``queries.csv`` (per query), ``curves.csv``, ``accuracy_curves.png``,
  ``rates.png``, ``<method>_<dataset>-<split>.csv`` (BOP results), ``run.json`` (the config given, the estimator
  and template settings resolved, the network, the machine),
  ``templates/obj_XXXXXX.safetensors`` (posematcher; reused by a later run only when everything it depends on
  is the same: dataset root, reference split and its annotations, view ids, weights, points, sampling, crop size
  and pad, seed; else rebuilt),
  and ``viz/`` PNGs with ``viz_dir``.

Settings (:class:`EvalConfig`): ``estimator`` and ``template`` change fields of
:class:`~posematcher.pose.config.EstimatorConfig` and :class:`~posematcher.pose.config.TemplateConfig` (the others
are the weights' recorded settings), e.g. ``template={"view_percent": 25}`` (the template-count ablation) or
``estimator={"refine": "2d"}``; the network ablations are ``prune`` (percent pruned after each IO-Layer, 10-90;
the paper: 50), ``match_threshold``, ``grayscale`` and ``layer`` (``io`` / ``onepose``: these two change the
network, so trained weights must have been trained that way).

Example:
    >>> s = evaluate("data/hope_bench", "runs/sift", EvalConfig(method="sift", objects=(1, 2)))     # doctest: +SKIP
    >>> s["mean"]["add_s_01d"]                                                                      # doctest: +SKIP
"""
from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ..model.config import network_overrides as _network_overrides
from .metrics import box_iou

__all__ = ["EvalConfig", "evaluate", "METHODS", "ONBOARDINGS", "parse_objects", "network_overrides", "template_for",
           "cached_template", "detection_source", "query_box"]

METHODS = ("posematcher", "sift")
ONBOARDINGS = ("refs", "mesh")
# EstimatorConfig fields the SIFT baseline's settings (SiftConfig) share
SIFT_SHARED = ("crop_size", "crop_pad", "reproj_px", "ransac_iters", "ransac_confidence", "seed")


@dataclass(frozen=True)
class EvalConfig:
    """Settings of :func:`evaluate` (see the module docstring).

    Attributes:
        method: ``"posematcher"`` or ``"sift"``.
        split, ref_split: the evaluated split and the reference views' split.
        objects: object ids or names (None: all); max_queries: per object, the first ones (None: all).
        detections: a detections JSON, ``"gt"``, ``"none"`` (no box: each query's whole image, the object found
            by :meth:`PoseEstimator.localise`; its box's IoU with the visible box is recorded), or None (the
            dataset's detections, else the ground-truth boxes).
        weights, use_kernels: the network (:mod:`posematcher.pose.weights`) and the C++ kernel path.
        onboarding: where the templates come from: ``"refs"`` (the reference split ``ref_split``, BOP's
            image-based setting) or ``"mesh"`` (``onboarding_views`` views rendered from the dataset's
            ``models/obj_XXXXXX.ply``, BOP's model-based setting: :meth:`ReferenceViews.from_mesh`).
        estimator: :class:`~posematcher.pose.config.EstimatorConfig` fields to change, e.g. ``{"rotations": (0,),
            "retrieval_views": 5}``; the others are the weights' settings (:meth:`EstimatorConfig.for_model`).
            The SIFT baseline takes those of its own settings it shares (``crop_size``, ``crop_pad``,
            ``reproj_px``, ``ransac_iters``, ``ransac_confidence``, ``seed``).
        template: :class:`~posematcher.pose.config.TemplateConfig` fields to change, e.g. ``{"max_points": 4096,
            "view_percent": 25}`` (SIFT: ``view_percent``).
        prune, match_threshold, grayscale, layer: network config changes (ablations; None / False: the
            network's): percent pruned after each IO-Layer, the coarse match threshold, grayscale input, the
            attention layer type (``"io"`` / ``"onepose"``; these last two need weights trained that way).
        viz_dir, viz_max: visualisation PNGs (per object at most ``viz_max``).
        templates_dir: where templates are cached and reused (None: ``OUT/templates``).
    """
    method: str = "posematcher"
    split: str = "test"
    ref_split: str = "train"
    objects: tuple[int, ...] | str | None = None
    max_queries: int | None = None
    detections: str | None = None
    weights: str | None = None
    use_kernels: bool = True
    onboarding: str = "refs"
    onboarding_views: int = 100
    estimator: Mapping[str, Any] = field(default_factory=dict)
    template: Mapping[str, Any] = field(default_factory=dict)
    prune: float | None = None
    match_threshold: float | None = None
    grayscale: bool = False
    layer: str | None = None
    viz_dir: str | None = None
    viz_max: int = 5
    templates_dir: str | None = None

    def __post_init__(self) -> None:
        from ..checks import check_choice, check_int, check_real
        from ..pose.config import EstimatorConfig, TemplateConfig, check_overrides

        check_choice(self.method, "method", METHODS)
        check_choice(self.onboarding, "onboarding", ONBOARDINGS)
        check_int(self.onboarding_views, "onboarding_views", min=1)
        object.__setattr__(self, "estimator", check_overrides(EstimatorConfig, self.estimator, "estimator"))
        object.__setattr__(self, "template", check_overrides(TemplateConfig, self.template, "template"))
        if self.prune is not None:
            check_real(self.prune, "prune", min=0, max=100, max_open=True, note="percent pruned after each layer")
        if self.match_threshold is not None:
            check_real(self.match_threshold, "match_threshold", min=0, max=1, max_open=True)
        if self.max_queries is not None:
            check_int(self.max_queries, "max_queries", min=1)
        check_int(self.viz_max, "viz_max", min=0)
        if self.layer is not None:
            check_choice(self.layer, "layer", ("io", "onepose"))

    def template_config(self, model=None):
        """The :class:`~posematcher.pose.config.TemplateConfig` of this run: ``template`` over the settings
        recorded with ``model``'s weights."""
        from ..pose.config import TemplateConfig

        return TemplateConfig.for_model(model, **self.template)


def network_overrides(cfg: EvalConfig, n_layers: int = 3) -> dict:
    """The network config changes of the ablation flags (:func:`posematcher.model.config.network_overrides`)."""
    return _network_overrides(prune=cfg.prune, layer=cfg.layer, match_threshold=cfg.match_threshold,
                              grayscale=cfg.grayscale, refine=cfg.estimator.get("refine"), n_layers=n_layers)


def parse_objects(spec: str | Sequence | None, ds) -> tuple[int, ...] | None:
    """Object ids from ``"1,5,hope/ketchup"`` (ids, or names of the dataset's ``models/objects.json``);
    ValueError naming an unknown one."""
    if spec is None:
        return None
    items = [s.strip() for s in (spec.split(",") if isinstance(spec, str) else map(str, spec)) if s.strip()]
    if not items:
        raise ValueError("objects: expected a comma-separated list of object ids")
    names: dict[str, int] = {}
    p = ds.models_dir / "objects.json"
    if p.is_file():
        try:
            for k, v in json.loads(p.read_text()).items():
                n = v.get("name", "") if isinstance(v, dict) else str(v)
                names[n] = int(k)
                names[n.split("/")[-1]] = int(k)
        except (json.JSONDecodeError, ValueError, AttributeError):
            names = {}
    out = []
    for it in items:
        if it.isdigit():
            oid = int(it)
        elif it in names:
            oid = names[it]
        else:
            raise ValueError(f"objects: {it!r} is neither an object id nor an object name of {ds.root} "
                             f"(objects: {ds.obj_ids})")
        if oid not in ds.obj_ids:
            raise ValueError(f"objects: unknown object id {oid}; {ds.root} has objects {ds.obj_ids}")
        out.append(oid)
    return tuple(dict.fromkeys(out))


def _visib_fract(ds, sid: int, im: int, k: int) -> float:
    """visib_fract of ground-truth instance ``k`` (1.0 where the split has no scene_gt_info, as
    :meth:`~posematcher.data.bop.BopDataset.instances`)."""
    if not (ds.split_dir / f"{sid:06d}" / "scene_gt_info.json").is_file():
        return 1.0
    info = ds.scene_gt_info(sid).get(im, [])
    return float(info[k].get("visib_fract", 1.0)) if k < len(info) else 1.0


def _queries(ds, obj_ids: set[int] | None) -> list[tuple[int, int, int, int]]:
    """(scene_id, im_id, obj_id, gt_idx) of the evaluated instances.

    With ``test_targets_bop19.json`` (a test split): for each target (scene, image, object, inst_count), the
    ``inst_count`` ground-truth instances of that object in the image with the highest ``visib_fract`` (ties in
    annotation order), as bop_toolkit's ``eval_calc_scores.py`` picks the valid GT poses (its default
    ``visib_gt_min = -1``).  Else every annotated instance with visib_fract >= 0.1 and >= 64 visible pixels."""
    tpath = ds.root / "test_targets_bop19.json"
    out = []
    if tpath.is_file() and ds.split.startswith("test"):
        for tg in ds.test_targets():
            if obj_ids is not None and tg["obj_id"] not in obj_ids:
                continue
            if tg["scene_id"] not in ds.scene_ids:
                continue
            sid, im = tg["scene_id"], tg["im_id"]
            ks = [k for k, g in enumerate(ds.gts(sid, im)) if g[0] == tg["obj_id"]]
            ks = sorted(ks, key=lambda k: -_visib_fract(ds, sid, im, k))[: int(tg.get("inst_count", 1))]
            out += [(sid, im, tg["obj_id"], k) for k in sorted(ks)]
    else:
        out = [(x.scene_id, x.im_id, x.obj_id, x.gt_idx)
               for x in ds.instances(0.1, 64, None if obj_ids is None else sorted(obj_ids))]
    return out


def detection_source(root: str | Path, cfg: EvalConfig) -> tuple[str, dict | None]:
    """The boxes ``evaluate`` crops the queries of the BOP dataset ``root`` with: ``(name, detections)``, the
    detections (:func:`posematcher.data.bop.load_detections`) of ``cfg.detections`` (a file), else of the file
    ``dataset_info.json`` names, else ``("gt", None)``: the ground-truth visible boxes (also ``cfg.detections ==
    "gt"``).  :func:`query_box` picks a query's box from them."""
    from ..data.bop import load_detections

    root = Path(root)
    if cfg.detections in ("gt", "none"):
        return cfg.detections, None
    if cfg.detections is not None:
        return str(cfg.detections), load_detections(cfg.detections)
    info = root / "dataset_info.json"
    if info.is_file():
        try:
            name = json.loads(info.read_text()).get("detections")
        except json.JSONDecodeError:
            name = None
        if name and (root / name).is_file():
            return name, load_detections(root / name)
    return "gt", None


def query_box(ds, dets, sid, im, oid, k) -> list[float] | None:
    """The box ``[x, y, w, h]`` ``evaluate`` crops the query (scene ``sid``, image ``im``, object ``oid``, its
    ground-truth instance ``k``) of the BOP split ``ds`` with: without detections (``dets`` None, as
    :func:`detection_source` gives them) its ground-truth visible box (None without one); with detections, the
    object's detection in the image that overlaps that box most (its first one when it has one only or the query
    has no ground-truth box), None when the object has no detection in the image."""
    info = ds.scene_gt_info(sid).get(im, []) if (ds.split_dir / f"{sid:06d}" / "scene_gt_info.json").is_file() \
        else []
    gt_box = [float(x) for x in info[k]["bbox_visib"]] if k < len(info) else None
    if gt_box is not None and gt_box[2] <= 0:
        gt_box = None
    if dets is None:
        return gt_box
    cands = [d for d in dets.get((sid, im), []) if d["obj_id"] == oid]
    if not cands:
        return None
    if gt_box is None or len(cands) == 1:
        return cands[0]["bbox"]
    return max(cands, key=lambda d: box_iou(d["bbox"], gt_box))["bbox"]


def _template_key(views, tcfg, wid: str | None) -> dict:
    """Everything a cached template depends on, as its metadata records it (:func:`posematcher.pose.build_template`):
    the source of the views (dataset root, reference split, annotations id), which views, the weights, and the
    :class:`~posematcher.pose.config.TemplateConfig` ``tcfg`` (point budget, sampling, crop, seed, rotated copies).
    The network architecture is checked apart (its backbone)."""
    from ..pose import select_views_fps

    return {"source": views.source, "view_ids": [int(views.view_ids[i])
                                                 for i in select_views_fps(views.R, tcfg.view_percent)],
            "weights_id": wid, "max_points": tcfg.max_points, "view_percent": float(tcfg.view_percent),
            "sampling": tcfg.sampling, "crop_size": tcfg.crop_size, "crop_pad": float(tcfg.crop_pad),
            "seed": tcfg.seed, "rotations": [float(a) for a in tcfg.rotations]}


# metadata fields added after the format's first files, with the value those files had
_TEMPLATE_KEY_DEFAULTS = {"rotations": [0.0]}


def _template_ok(tpl, want: dict) -> bool:
    """Whether ``tpl``'s metadata matches ``want`` (:func:`_template_key`) in every field; a missing field (an
    older file) never matches, except those of ``_TEMPLATE_KEY_DEFAULTS``, which take the value they had."""
    m = {**_TEMPLATE_KEY_DEFAULTS, **tpl.meta}
    return all(k in m and m[k] == v for k, v in want.items())


def template_for(views, path: str | Path | None, tcfg, model, wid: str | None, *, save: bool = True,
                 progress: bool = False):
    """The template of ``views`` that ``evaluate`` uses: the file ``path`` when it loads and was built from the same
    views, weights and template settings (:func:`_template_key`, the same backbone), else one built here with the
    :class:`~posematcher.pose.config.TemplateConfig` ``tcfg`` (:meth:`EvalConfig.template_config`; written to
    ``path`` when ``save``).  ``path`` None: always built."""
    from ..pose import Template, build_template

    want = _template_key(views, tcfg, wid)
    tpl = None
    if path is not None and Path(path).is_file():
        try:
            tpl = Template.load(path)
        except ValueError:
            tpl = None
        if tpl is not None and not (_template_ok(tpl, want) and tpl.model_config.backbone == model.config.backbone):
            tpl = None
    if tpl is None:
        tpl = build_template(views, model=model, weights_id=wid, config=tcfg, progress=progress)
        if save and path is not None:
            tpl.save(path)
    return tpl


def cached_template(templates: str | Path | None, ref, obj_id: int, model, weights_id: str | None):
    """Object ``obj_id``'s template as ``evaluate`` (default :class:`EvalConfig`) would use it:
    ``templates/obj_<id>.safetensors`` (an evaluate output's ``templates/``) when evaluate would reuse it for
    ``model``'s weights and recorded template settings, else a template built the same way from the reference split
    ``ref`` (a :class:`posematcher.data.bop.BopDataset`) and not written (:func:`template_for`).  ``templates``
    None: always built.  For the diagnostics (:mod:`posematcher.eval.diagnostics`) and scripts that rerun the
    estimator on an evaluate run's objects."""
    from ..pose import ReferenceViews

    cfg = EvalConfig()
    path = Path(templates) / f"obj_{int(obj_id):06d}.safetensors" if templates else None
    return template_for(ReferenceViews.from_bop(ref, obj_id, cfg.ref_split), path, cfg.template_config(model), model,
                        weights_id, save=False)


def evaluate(bop_dir: str | Path, out: str | Path, cfg: EvalConfig | None = None, progress: bool = True,
             log: Callable[[str], None] | None = None, on_query: Callable[[dict], None] | None = None) -> dict:
    """Runs the evaluation (module docstring) and returns the ``summary.json`` dict.  ``on_query(record)`` is
    called after each query (the demo prints from it; the per-query progress bar is then off).  ``progress``:
    progress bars (template building, queries); ``log``: where the per-object messages go."""
    from tqdm import tqdm

    from ..data.bop import BopDataset
    import torch

    from ..ops import CORE_ISA
    from ..ops.cpu import cpu_model_name
    from ..pose import PoseEstimator, ReferenceViews, SiftEstimator
    from ..pose.weights import load_model
    from . import report
    from .metrics import metrics_dataset, metrics_index, model_points_for_metrics, pose_errors, rates, summary_dict
    from .viz import draw_estimate, save_png

    cfg = cfg or EvalConfig()
    log = log or (lambda s: None)
    root = Path(bop_dir)
    ds = BopDataset(root, split=cfg.split)
    mds = metrics_dataset(root, cfg.split)      # diameters, symmetries and meshes of the metrics
    ref_ds = BopDataset(root, split=cfg.ref_split)
    obj_ids = parse_objects(cfg.objects, ds) if cfg.objects is not None else None
    queries = _queries(ds, None if obj_ids is None else set(obj_ids))
    by_obj: dict[int, list] = {}
    for q in queries:
        by_obj.setdefault(q[2], []).append(q)
    if cfg.max_queries is not None:
        by_obj = {k: v[: cfg.max_queries] for k, v in by_obj.items()}
    if obj_ids is not None:
        missing = [o for o in obj_ids if o not in by_obj]
        if missing:
            raise ValueError(f"objects: no query of object(s) {missing} in {ds.split_dir}")
    if not by_obj:
        raise ValueError(f"{ds.split_dir}: no query to evaluate")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    det_name, dets = detection_source(root, cfg)
    whole = det_name == "none"
    log(f"evaluate {cfg.method} on {root} ({cfg.split}): {sum(map(len, by_obj.values()))} queries of "
        f"{len(by_obj)} objects; boxes: {det_name}")
    names = {}
    onames = ds.models_dir / "objects.json"
    if onames.is_file():
        try:
            names = {k: (v.get("name", "") if isinstance(v, dict) else str(v))
                     for k, v in json.loads(onames.read_text()).items()}
        except (json.JSONDecodeError, AttributeError):
            names = {}
    sym_ids = set(mds.symmetric_obj_ids)
    model = None
    wid = None
    ov = network_overrides(cfg)
    if cfg.method == "posematcher":
        model, wid = load_model(cfg.weights, use_kernels=cfg.use_kernels, overrides=ov)
        log(f"network {model.config.name} ({wid}), kernels {'on' if cfg.use_kernels else 'off'}")
    tcfg = cfg.template_config(model)
    tdir = Path(cfg.templates_dir) if cfg.templates_dir else out / "templates"
    records: list[dict] = []
    est_config = None
    onboarding: dict[int, dict] = {}       # seconds per object: rendering the views (mesh), and with the template
    per_obj: dict[int, dict] = {}
    diameters = {}
    total_time, t_build = 0.0, 0.0
    n_total = sum(len(v) for v in by_obj.values())
    bar = tqdm(total=n_total, desc=f"evaluate {cfg.method}", unit="query", disable=not progress or on_query is not None,
               dynamic_ncols=True)                 # an on_query callback reports the progress itself
    try:
        for oid in sorted(by_obj):
            qs = by_obj[oid]
            diameter = mds.diameter(oid)
            diameters[oid] = diameter
            mdl = mds.load_model(oid)
            index = metrics_index(mdl.vertices, "auto" if cfg.use_kernels else "torch")
            proj_pts = model_points_for_metrics(mdl.vertices, 5000)
            symmetric = oid in sym_ids
            t0 = time.perf_counter()
            if cfg.onboarding == "mesh":
                views = ReferenceViews.from_mesh(ds.models_dir / f"obj_{oid:06d}.ply", cfg.onboarding_views,
                                                 units="mm", obj_id=oid, symmetric=symmetric,
                                                 name=names.get(str(oid)) or None)
            else:
                views = ReferenceViews.from_bop(ref_ds, oid, cfg.ref_split)
            if cfg.method == "sift":
                kw = {k: v for k, v in cfg.estimator.items() if k in SIFT_SHARED}
                if tcfg.view_percent < 100:
                    from ..pose import select_views_fps

                    views = views.subset(select_views_fps(views.R, tcfg.view_percent))
                est = SiftEstimator(views, progress=progress and len(views) > 50, **kw)
                n_pts = est.num_points
            else:
                tpl = template_for(views, tdir / f"obj_{oid:06d}.safetensors", tcfg, model, wid, progress=progress)
                est = PoseEstimator(tpl, model=model, use_kernels=cfg.use_kernels, **cfg.estimator)
                est_config = est.config
                n_pts = tpl.num_points
            t_build += time.perf_counter() - t0
            onboarding[oid] = {"render": round(getattr(views, "render_seconds", 0.0), 2),
                               "total": round(time.perf_counter() - t0, 2)}
            log(f"object {oid} {names.get(str(oid), '')}: {len(views)} reference views, {n_pts} points "
                f"({time.perf_counter() - t0:.1f} s)")
            errs: dict[str, list] = {"add": [], "proj": [], "rot": [], "trans": []}
            n_viz = 0
            for (sid, im, _, k) in qs:
                rgb = ds.read_rgb(sid, im)
                K, _ = ds.camera(sid, im)
                _, R_gt, t_gt = ds.gts(sid, im)[k]
                box = query_box(ds, dets, sid, im, oid, k)
                loc_iou = None
                if whole:                      # no box: the estimator finds the object in the whole image
                    res = est.estimate(rgb, K, None)
                    loc_iou = 0.0 if res.bbox is None or box is None else box_iou(res.bbox, box)
                    box = res.bbox
                elif box is None:
                    from ..pose import PoseResult

                    res = PoseResult(None, None, 0.0, 0, {}, {"total": 0.0}, "no detection of the object")
                else:
                    res = est.estimate(rgb, K, box)
                total_time += res.timings.get("total", 0.0) / 1e3
                e = pose_errors(index, symmetric, res.R, res.t, R_gt, t_gt, K, proj_pts)
                e0 = pose_errors(index, symmetric, res.R_init, res.t_init, R_gt, t_gt, K, proj_pts) \
                    if res.R_init is not None else e
                for kk in errs:
                    errs[kk].append(e[kk])
                rec = {"scene_id": sid, "im_id": im, "obj_id": oid, "gt_idx": k, "score": res.score,
                       "R": None if res.R is None else np.asarray(res.R).tolist(),
                       "t": None if res.t is None else np.asarray(res.t).tolist(),
                       "time": res.timings.get("total", 0.0) / 1e3, "n_matches": res.n_matches,
                       "n_inliers": res.n_inliers,
                       "err_add": e["add"], "err_proj": e["proj"], "err_rot": e["rot"], "err_trans": e["trans"],
                       "err_add_init": e0["add"], "err_trans_init": e0["trans"], "reason": res.reason,
                       "diameter": diameter, "symmetric": symmetric, "timings": dict(res.timings),
                       "loc_iou": loc_iou,
                       "candidates": [{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in c.items()}
                                      for c in res.candidates]}
                records.append(rec)
                if cfg.viz_dir is not None and n_viz < cfg.viz_max and box is not None:
                    cap = (f"obj {oid} scene {sid} im {im}: " + ("no pose: " + str(res.reason) if res.R is None else
                           f"ADD{'-S' if symmetric else ''} {e['add']:.1f} mm = {e['add'] / diameter:.3f} d"))
                    img = draw_estimate(rgb, K, res, R_gt, t_gt, mdl.vertices, mdl.faces, box, cap)
                    rec["viz"] = str(save_png(Path(cfg.viz_dir) / f"obj{oid:06d}_s{sid:06d}_im{im:06d}.png", img))
                    n_viz += 1
                if on_query is not None:
                    on_query(rec)
                bar.update(1)
            per_obj[oid] = {**rates(errs["add"], errs["proj"], errs["rot"], errs["trans"], diameter), "n": len(qs)}
    finally:
        bar.close()
    summary = summary_dict(cfg.method, per_obj, total_time / max(1, len(records)))
    report.write_summary(out / "summary.json", summary)
    report.write_tables(out, summary, names, f"{cfg.method} on {ds.name} ({cfg.split})")
    report.write_queries_csv(out / "queries.csv", records)
    curves = report.write_curves(out / "curves.csv", records, diameters)
    report.plot_curves(out, curves, names, cfg.method)
    report.plot_rates(out, summary, names)
    report.write_bop_results(out / f"{cfg.method}_{ds.name}-{cfg.split}.csv", records)
    run = {"config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(cfg).items()},
           # the settings resolved (the defaults, the weights' recorded ones, the config's)
           "estimator": None if est_config is None else dataclasses.asdict(est_config),
           "template": None if cfg.method == "sift" else dataclasses.asdict(tcfg),
           "dataset": str(root), "metrics_models": mds.models_dir.name, "boxes": det_name, "weights_id": wid, "network_overrides": ov,
           "network": None if model is None else model.config.to_dict(),
           "localisation": _localisation(records) if whole else None,
           "setup_seconds": round(t_build, 2), "onboarding": cfg.onboarding, "onboarding_seconds": onboarding, "n_failures": sum(r["R"] is None for r in records),
           "failure_reasons": _top_reasons(records),
           # the machine the seconds were measured on
           "cpu": cpu_model_name(), "threads": torch.get_num_threads(), "kernels_isa": CORE_ISA}
    (out / "run.json").write_text(json.dumps(run, indent=1, default=str) + "\n")
    return summary


def _localisation(records: Sequence[dict]) -> dict:
    """The localisation of a run without boxes: mean IoU of the box found with the visible box, the share at IoU
    >= 0.5 (recall@0.5), and the median of the localisation pass's milliseconds."""
    ious = np.asarray([r["loc_iou"] for r in records if r["loc_iou"] is not None], np.float64)
    ms = [r["timings"].get("localise", 0.0) for r in records]
    return {"n": int(len(ious)), "mean_iou": round(float(ious.mean()), 4) if len(ious) else None,
            "recall_50": round(float((ious >= 0.5).mean()), 4) if len(ious) else None,
            "localise_ms_median": round(float(np.median(ms)), 1) if ms else None}


def _top_reasons(records: Sequence[dict], n: int = 5) -> dict[str, int]:
    c: dict[str, int] = {}
    for r in records:
        if r["reason"]:
            key = r["reason"].split("(")[0].strip()
            c[key] = c.get(key, 0) + 1
    return dict(sorted(c.items(), key=lambda kv: -kv[1])[:n])
