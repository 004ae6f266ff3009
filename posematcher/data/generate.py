"""Dataset generation: the training render cache and the fixed one-shot HOPE benchmark, both in BOP format.

* :func:`render_training_set` (``posematcher render``): one ``train_pbr`` scene per object, views on a Fibonacci
  sphere with a random in-plane roll per object (+ a small jitter per view) and random distances, random light
  and random backgrounds (material images, noise, patterns, other renders). The three-view Dataset reads it.
* :func:`make_benchmark`: a one-shot benchmark (reference ``train`` + query ``test`` split, targets, jittered
  detections) of any objects: the demo's, the tests', ``scripts/make_val_benchmark.py``'s.
* :func:`make_hope_benchmark` (``posematcher make-benchmark hope``), its preset: the 13 held-out HOPE scans, fixed
  seed, the Linemod camera; ``train`` = 200 reference views per object (Fibonacci sphere, plain black background, fixed
  light), ``test`` = 30 query views per object (uniform rotation, diameter spanning 80-240 px, random
  backgrounds and lights), ``test_targets_bop19.json`` and a detections JSON whose boxes are the GT visible boxes
  jittered by up to 10 % of their size. Its backgrounds use only procedural textures and the LIBERO material images
  (installed with the HOPE scans), so the set does not depend on robosuite being installed.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import time
import warnings
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .bop import BopWriter, mask_bbox, write_detections, write_json
from .geometry import check_K, fibonacci_sphere, look_at, random_rotation
from .objects import HOPE_OBJECTS, ObjectModel, ObjectRef, load_object, select
from .render import BackgroundSampler, Light, Renderer, random_light
from .textures import evaluation_texture_paths, plain_texture, print_texture
from .three_view import distance_for_span

__all__ = ["LINEMOD_K", "render_training_set", "make_benchmark", "make_hope_benchmark", "default_K",
           "DETECTIONS_NAME", "reference_frames", "render_reference_views"]

LINEMOD_K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
# The benchmark's camera, as the task fixes it (Linemod's, rounded).
BENCH_K = np.array([[572.4, 0.0, 325.3], [0.0, 572.4, 242.0], [0.0, 0.0, 1.0]])
BENCH_SIZE = (640, 480)
BENCH_VERSION = 1


def default_K(width: int, height: int) -> np.ndarray:
    """The benchmark (Linemod) camera for 640x480; scaled focal and centred principal point otherwise."""
    if (width, height) == BENCH_SIZE:
        return BENCH_K.copy()
    f = 572.4 * width / 640.0
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def _progress(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="img", disable=not enabled, dynamic_ncols=True)


def place_object(diameter: float, K: np.ndarray, span_px: float, size: tuple[int, int],
           rng: np.random.Generator | None, margin: float = 0.5) -> np.ndarray:
    """Translation putting the object (diameter spanning ``span_px``) at a random image position such that a
    disc of radius ``margin * span_px`` around its centre stays inside the image (centred when rng is None)."""
    W, H = size
    z = distance_for_span(diameter, 0.5 * (K[0, 0] + K[1, 1]), span_px)
    r = margin * span_px
    if rng is None:
        u, v = K[0, 2], K[1, 2]
    else:
        u = rng.uniform(min(r, W / 2), max(W - r, W / 2))
        v = rng.uniform(min(r, H / 2), max(H - r, H / 2))
    return z * (np.linalg.inv(K) @ np.array([u, v, 1.0]))


def reference_frames(renderer: Renderer, obj: ObjectModel, K: np.ndarray, n_views: int, span_px: float):
    """The reference views of ``obj`` (the one recipe of the benchmarks' ``train`` split and of onboarding from a
    mesh): ``n_views`` directions on a Fibonacci sphere, the object centred with its diameter spanning ``span_px``,
    the default fixed light, a black background.  Yields ``(R [3, 3], t [3] mm, RenderOutput)``."""
    W, H = renderer.width, renderer.height
    for d in fibonacci_sphere(n_views):
        R, _ = look_at(d, 1.0)
        t = place_object(obj.diameter, K, span_px, (W, H), None, margin=0.5)
        yield R, t, renderer.render(obj, K, R, t, Light(), background=(0, 0, 0))


def render_reference_views(obj: ObjectModel, n_views: int = 100, *, size: tuple[int, int] = (320, 320),
                           span_px: float = 240.0, K: np.ndarray | None = None, progress: bool = False) -> list[dict]:
    """:func:`reference_frames` of ``obj`` rendered here: dicts ``{"rgb" uint8 [H, W, 3], "mask" bool [H, W],
    "depth" float32 [H, W] mm, "K", "R", "t"}``.  ``size`` (W, H) fits the object (``span_px``) and the template
    crop's margin; ``K``: default the benchmark camera's focal length (572.4 px, as the benchmarks' reference views:
    the same perspective at the same span) centred on the image."""
    if isinstance(n_views, bool) or not isinstance(n_views, int) or n_views < 1:
        raise ValueError(f"views: expected an int >= 1, got {n_views!r}")
    W, H = int(size[0]), int(size[1])
    f = float(BENCH_K[0, 0])
    K = np.array([[f, 0.0, (W - 1) / 2.0], [0.0, f, (H - 1) / 2.0], [0.0, 0.0, 1.0]]) if K is None else check_K(K)
    renderer = Renderer(W, H)
    out = []
    bar = _progress(n_views, "render views", progress)
    try:
        for R, t, r in reference_frames(renderer, obj, K, n_views, span_px):
            out.append({"rgb": r.rgb, "mask": r.mask, "depth": r.depth, "K": K.copy(), "R": R, "t": t})
            bar.update(1)
    finally:
        bar.close()
        renderer.release()
    return out


def _write_info(root: Path, info: dict) -> None:
    p = root / "dataset_info.json"
    cur = json.loads(p.read_text()) if p.is_file() else {}
    cur.update(info)
    write_json(p, cur)


def _check_fraction(name: str, v: object, hi: float, hi_text: str) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= hi:
        raise ValueError(f"{name}: expected a fraction in [0, {hi_text}], got {v!r}")


def render_training_set(objects: str | Sequence[ObjectRef], out: str | Path, *, views: int = 250,
                        inplane_jitter_deg: float = 10.0, size: tuple[int, int] = (640, 480),
                        K: np.ndarray | None = None, span_px: tuple[float, float] = (150.0, 400.0), seed: int = 0,
                        rgb_ext: str = ".jpg", limit: int | None = None, progress: bool = True,
                        overwrite: bool = False, log: Callable[[str], None] | None = None,
                        print_textures: float = 0.0, plain_textures: float = 0.0) -> dict:
    """Renders ``objects`` (a :func:`~posematcher.data.objects.select` spec or refs) into a BOP ``train_pbr``
    cache at ``out`` (scene id = obj id). Returns a summary dict (also written to ``dataset_info.json``).

    ``print_textures``: the fraction (in [0, 1]) of the procedurally textured objects whose texture becomes a
    packaging-like print (:func:`~posematcher.data.textures.print_texture`: text, logos, colour blocks), drawn
    with a generator of its own, so 0 (default) renders exactly what it rendered before the option existed.
    ``plain_textures``: a further fraction (``print_textures + plain_textures <= 1``) whose texture becomes a
    texture-poor plain colour with a few marks (:func:`~posematcher.data.textures.plain_texture`), from the same
    draw (so 0 leaves the print choice and every pose unchanged).

    Objects that fail to load are skipped with a message (their obj id stays unused)."""
    refs = select(objects) if isinstance(objects, str) else list(objects)
    if limit is not None:
        refs = refs[:int(limit)]
    if not refs:
        raise ValueError("objects: the selection is empty")
    held = [r.name for r in refs if r.held_out]
    if held:
        warnings.warn(f"rendering {len(held)} held-out evaluation objects into a training cache: {held[:3]}...",
                      stacklevel=2)
    if views < 2:
        raise ValueError(f"views: expected >= 2 views per object (the sampler needs pairs), got {views}")
    _check_fraction("print_textures", print_textures, 1.0, "1")
    _check_fraction("plain_textures", plain_textures, 1.0 - print_textures,
                    f"1 - print_textures = {1 - print_textures:g}")
    W, H = int(size[0]), int(size[1])
    K = default_K(W, H) if K is None else check_K(K)
    out = Path(out)
    split_dir = out / "train_pbr"
    if split_dir.is_dir() and any(split_dir.iterdir()) and not overwrite:
        raise ValueError(f"out: {split_dir} already holds scenes; pass overwrite=True (--overwrite) to add to it")
    log = log or (lambda s: None)
    renderer = Renderer(W, H)
    bg = BackgroundSampler()
    writer = BopWriter(out, "train_pbr", rgb_ext=rgb_ext)
    dirs = fibonacci_sphere(views)
    t0 = time.perf_counter()
    n_frames, skipped, per_source, n_print, n_plain = 0, [], {}, 0, 0
    bar = _progress(len(refs) * views, "render", progress)
    try:
        for k, ref in enumerate(refs):
            obj_id = k + 1
            rng = np.random.default_rng([seed, obj_id])
            try:
                obj = load_object(ref)
            except (ValueError, FileNotFoundError) as exc:
                skipped.append({"name": ref.name, "reason": str(exc)})
                log(f"skipping {ref.name}: {exc}")
                bar.update(views)
                continue
            for note in obj.notes:
                log(f"{ref.name}: {note}")
            if print_textures + plain_textures > 0 and obj.texture_mode == "triplanar":
                gp = np.random.default_rng([seed, obj_id, 2])
                u = gp.random()
                if u < print_textures:
                    obj = dataclasses.replace(obj, texture=print_texture(gp, 256))
                    n_print += 1
                elif u < print_textures + plain_textures:
                    obj = dataclasses.replace(obj, texture=plain_texture(gp, 256))
                    n_plain += 1
            writer.write_models([obj], [obj_id])
            base_roll = rng.uniform(0.0, 360.0)
            for im_id, d in enumerate(dirs):
                R, _ = look_at(d, 1.0, inplane_deg=base_roll + rng.uniform(-inplane_jitter_deg, inplane_jitter_deg))
                t = place_object(obj.diameter, K, rng.uniform(*span_px), (W, H), rng, margin=0.35)
                r = renderer.render(obj, K, R, t, random_light(rng), bg.sample(rng, H, W))
                if rng.random() < 0.05:
                    bg.add(r.rgb)
                writer.add_frame(obj_id, im_id, r.rgb, r.depth, K, [(obj_id, R, t, r.mask)])
                n_frames += 1
                bar.update(1)
            writer.end_scene()
            per_source[ref.source] = per_source.get(ref.source, 0) + 1
            renderer.release()   # one object per scene: free its GPU buffers and textures
    finally:
        bar.close()
        writer.close()
    summary = {"kind": "posematcher training render cache", "objects": per_source, "frames": n_frames,
               "views_per_object": views, "size": [W, H], "seed": seed, "skipped": skipped,
               "seconds": round(time.perf_counter() - t0, 1)}
    if print_textures > 0:
        summary["print_textures"] = {"fraction": float(print_textures), "objects": n_print}
    if plain_textures > 0:
        summary["plain_textures"] = {"fraction": float(plain_textures), "objects": n_plain}
    _write_info(out, {"train_pbr": summary})
    return summary


def _sha256_tree(root: Path, patterns: Sequence[str]) -> str:
    h = hashlib.sha256()
    for pat in patterns:
        for p in sorted(root.glob(pat)):
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


DETECTIONS_NAME = "detections_gt-jitter.json"
HOPE_DETECTIONS_NAME = "detections_gt-jitter10_hope-test.json"


def _synthetic_K(width: int, height: int) -> np.ndarray:
    f = 1.2 * width
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def make_benchmark(objects: Sequence[ObjectModel | ObjectRef], out: str | Path, *, n_refs: int = 60,
                   n_queries: int = 10, size: tuple[int, int] = (320, 240), K: np.ndarray | None = None,
                   ref_span_px: float | None = None, query_span_px: tuple[float, float] | None = None,
                   jitter: float = 0.05, seed: int = 0, backgrounds: bool = True,
                   background_images: Sequence[str | Path] = (), obj_ids: Sequence[int] | None = None,
                   names: Sequence[str] | None = None, detections_name: str = DETECTIONS_NAME,
                   kind: str = "posematcher synthetic one-shot benchmark", version: int | None = None,
                   camera_json: bool = False, progress: bool = False, overwrite: bool = False) -> dict:
    """Writes a one-shot BOP benchmark of ``objects`` to ``out``; deterministic in ``seed``.

    ``train`` = ``n_refs`` reference views per object on a Fibonacci sphere (black background, fixed light, centred,
    the diameter spanning ``ref_span_px``), ``test`` = ``n_queries`` queries per object (uniformly random rotation,
    diameter spanning ``query_span_px``, random position, light and background; per object the random stream is
    ``default_rng([seed, obj_id])``), ``test_targets_bop19.json`` and ``detections_name``: the visible boxes with
    each side jittered by up to ``jitter`` of the box size (four draws per query, also for a query whose object is
    not visible, which gets no detection).  Scene id = obj id.

    Args:
        objects: :class:`ObjectModel` or :class:`ObjectRef` (loaded one at a time, when its turn comes).
        size: (W, H).  K: the camera (default: focal 1.2 W, centred).  ref_span_px / query_span_px default to 75 %
            and 40-75 % of H.
        backgrounds: random query backgrounds (procedural textures, plus ``background_images``), else black.
        obj_ids: default 1..n.  names: the names recorded in the summary (default: the objects' names).
        detections_name, kind, version: the file name and the summary's ``kind`` / ``version`` (None: none).
        camera_json: also write ``camera.json`` (fx, fy, cx, cy, width, height, depth_scale).

    Returns the summary (merged into ``dataset_info.json``): kind, version, seed, objects, counts, size, spans,
    detections, bbox_jitter, ``annotations_sha256`` (scene_gt / scene_camera, targets, detections) and seconds.

    Example:
        >>> from posematcher.data.procedural import textured_box
        >>> make_benchmark([textured_box()], "demo_data", n_refs=60, n_queries=10)           # doctest: +SKIP
    """
    out = Path(out)
    if (out / "test").is_dir() and any((out / "test").iterdir()) and not overwrite:
        raise ValueError(f"out: {out} already holds a benchmark; pass overwrite=True (--overwrite) to rewrite it")
    objects = list(objects)
    if not objects:
        raise ValueError("objects: expected at least one ObjectModel or ObjectRef")
    for k, o in enumerate(objects):
        if not isinstance(o, (ObjectModel, ObjectRef)):
            raise TypeError(f"objects[{k}]: expected an ObjectModel or ObjectRef, got {type(o).__name__}")
    ids = list(range(1, len(objects) + 1)) if obj_ids is None else [int(i) for i in obj_ids]
    if len(ids) != len(objects):
        raise ValueError(f"obj_ids: expected {len(objects)} ids (one per object), got {len(ids)}")
    if names is not None and len(names) != len(objects):
        raise ValueError(f"names: expected {len(objects)} names (one per object), got {len(names)}")
    if isinstance(n_refs, bool) or not isinstance(n_refs, int) or n_refs < 1:
        raise ValueError(f"n_refs: expected an int >= 1, got {n_refs!r}")
    if isinstance(n_queries, bool) or not isinstance(n_queries, int) or n_queries < 1:
        raise ValueError(f"n_queries: expected an int >= 1, got {n_queries!r}")
    W, H = int(size[0]), int(size[1])
    K = _synthetic_K(W, H) if K is None else check_K(K)
    ref_span = float(ref_span_px or 0.75 * H)
    q_span = tuple(float(x) for x in (query_span_px or (0.4 * H, 0.75 * H)))
    renderer = Renderer(W, H)
    bg = BackgroundSampler(tuple(background_images))
    t0 = time.perf_counter()
    train = BopWriter(out, "train", rgb_ext=".png", depth_scale=0.1)
    test = BopWriter(out, "test", rgb_ext=".png", depth_scale=0.1)
    targets, dets, recorded = [], [], {}
    bar = _progress(len(objects) * (n_refs + n_queries), "make-benchmark", progress)
    try:
        for k, (item, oid) in enumerate(zip(objects, ids)):
            obj: ObjectModel = load_object(item) if isinstance(item, ObjectRef) else item
            recorded[str(oid)] = obj.name if names is None else str(names[k])
            train.write_models([obj], [oid])
            for im_id, (R, t, r) in enumerate(reference_frames(renderer, obj, K, n_refs, ref_span)):
                train.add_frame(oid, im_id, r.rgb, r.depth, K, [(oid, R, t, r.mask)])
                bar.update(1)
            train.end_scene()
            rng = np.random.default_rng([seed, oid])
            for im_id in range(n_queries):              # queries: uniform rotation, random span, bg and light
                R = random_rotation(rng)
                t = place_object(obj.diameter, K, rng.uniform(*q_span), (W, H), rng, margin=0.5)
                light = random_light(rng)
                back = bg.sample(rng, H, W) if backgrounds else (0, 0, 0)
                r = renderer.render(obj, K, R, t, light, back)
                test.add_frame(oid, im_id, r.rgb, r.depth, K, [(oid, R, t, r.mask)])
                targets.append({"im_id": im_id, "inst_count": 1, "obj_id": oid, "scene_id": oid})
                x, y, w, h = mask_bbox(r.mask)
                x0, x1 = x + w * rng.uniform(-jitter, jitter), x + w + w * rng.uniform(-jitter, jitter)
                y0, y1 = y + h * rng.uniform(-jitter, jitter), y + h + h * rng.uniform(-jitter, jitter)
                if w > 0:
                    x0, y0, x1, y1 = max(0.0, x0), max(0.0, y0), min(float(W), x1), min(float(H), y1)
                    dets.append({"scene_id": oid, "image_id": im_id, "category_id": oid, "score": 1.0,
                                 "bbox": [round(x0, 2), round(y0, 2), round(x1 - x0, 2), round(y1 - y0, 2)],
                                 "time": 0.0})
                bar.update(1)
            test.end_scene()
            renderer.release()       # one object per scene: free its GPU buffers and textures
    finally:
        bar.close()
        train.close()
        test.close()
        renderer.release()
    write_json(out / "test_targets_bop19.json", targets)
    write_detections(out / detections_name, dets)
    if camera_json:
        write_json(out / "camera.json", {"cx": K[0, 2], "cy": K[1, 2], "depth_scale": 0.1, "fx": K[0, 0],
                                         "fy": K[1, 1], "height": H, "width": W})
    summary = {"kind": kind, **({} if version is None else {"version": version}), "seed": seed,
               "objects": recorded, "refs_per_object": n_refs, "queries_per_object": n_queries, "size": [W, H],
               "query_span_px": list(q_span), "ref_span_px": ref_span, "detections": detections_name,
               "bbox_jitter": jitter,
               "annotations_sha256": _sha256_tree(out, ["*/*/scene_gt.json", "*/*/scene_camera.json",
                                                        "test_targets_bop19.json", detections_name]),
               "seconds": round(time.perf_counter() - t0, 1)}
    _write_info(out, summary)
    return summary


def make_hope_benchmark(out: str | Path, *, seed: int = 2023, n_refs: int = 200, n_queries: int = 30,
                        span_px: tuple[float, float] = (80.0, 240.0), ref_span_px: float = 240.0,
                        jitter: float = 0.1, progress: bool = True, overwrite: bool = False,
                        objects: Sequence[str] | None = None) -> dict:
    """Writes the fixed HOPE one-shot benchmark to ``out`` (see the module doc); deterministic in ``seed``: the
    preset of :func:`make_benchmark` with the benchmark camera and size, the LIBERO material backgrounds and
    ``camera.json``.

    ``objects`` restricts it to some HOPE names (for tests); the default is all 13 (obj_id = index in
    :data:`~posematcher.data.objects.HOPE_OBJECTS` + 1). Returns a summary (also in ``dataset_info.json``)."""
    names = list(HOPE_OBJECTS if objects is None else objects)
    bad = [n for n in names if n not in HOPE_OBJECTS]
    if bad:
        raise ValueError(f"objects: not HOPE objects: {bad}; expected names from {HOPE_OBJECTS}")
    out = Path(out)
    if (out / "test").is_dir() and any((out / "test").iterdir()) and not overwrite:
        raise ValueError(f"out: {out} already holds a benchmark; pass overwrite=True (--overwrite) to rewrite it")
    refs = {r.name.split("/", 1)[1]: r for r in select("hope")}
    libero = evaluation_texture_paths()
    return make_benchmark([refs[n] for n in names], out, n_refs=n_refs, n_queries=n_queries, size=BENCH_SIZE,
                          K=BENCH_K, ref_span_px=ref_span_px, query_span_px=span_px, jitter=jitter, seed=seed,
                          background_images=libero, obj_ids=[HOPE_OBJECTS.index(n) + 1 for n in names],
                          names=names, detections_name=HOPE_DETECTIONS_NAME,
                          kind="posematcher HOPE one-shot benchmark", version=BENCH_VERSION, camera_json=True,
                          progress=progress, overwrite=overwrite)
