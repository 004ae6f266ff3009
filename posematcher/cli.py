"""``posematcher`` command line: one subcommand per function ``add_<name>(subparsers)``.

To add a subcommand (demo, train, build-template, estimate, evaluate, bench): write ``add_<name>(sub)`` that
registers its parser with ``set_defaults(func=run)``, ``run(args) -> int``, and append it to ``SUBCOMMANDS``.
Import heavy modules inside ``run`` so ``posematcher --help`` stays fast.

Library errors (ValueError, TypeError, FileNotFoundError, a missing optional package) print one line on stderr
and exit with code 2, without a traceback.
"""
from __future__ import annotations

import argparse
import sys
from typing import Callable, Sequence

__all__ = ["main", "build_parser", "SUBCOMMANDS"]


def _size(s: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT (e.g. 640x480), got {s!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"expected positive WIDTHxHEIGHT, got {s!r}")
    return w, h


def _range(s: str) -> tuple[float, float]:
    try:
        lo, hi = (float(x) for x in s.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LO,HI (e.g. 150,400), got {s!r}") from None
    if not 0 < lo <= hi:
        raise argparse.ArgumentTypeError(f"expected 0 < LO <= HI, got {s!r}")
    return lo, hi


# ------------------------------------------------------------------------------------------------- render

def add_render(sub) -> None:
    p = sub.add_parser("render", help="render objects into a BOP train_pbr cache (the training data)",
                       description="Renders objects of the library as a BOP dataset (models/, train_pbr/<obj_id>/ "
                                   "with rgb, depth, mask_visib and the scene JSONs). Training reads this cache.")
    p.add_argument("--objects", required=True,
                   help="comma-separated: train | eval | a source (ycb, pybullet, random_urdfs, hope) | an object "
                        "name (ycb/011_banana) or glob (random_urdfs/00*) | a mesh file in mm")
    p.add_argument("--out", required=True, help="output dataset folder")
    p.add_argument("--views", type=int, default=250, help="views per object, on a Fibonacci sphere (default 250)")
    p.add_argument("--size", type=_size, default=(640, 480), help="image WIDTHxHEIGHT (default 640x480)")
    p.add_argument("--span", type=_range, default=(150.0, 400.0),
                   help="range of the object's diameter in pixels, LO,HI (default 150,400)")
    p.add_argument("--inplane-jitter", type=float, default=10.0,
                   help="per-view in-plane roll jitter in degrees around a random per-object roll (default 10)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--limit", type=int, default=None, help="render only the first N selected objects")
    p.add_argument("--png", action="store_true", help="write rgb as PNG instead of JPEG (BOP pbr uses JPEG)")
    p.add_argument("--overwrite", action="store_true", help="add to an existing cache")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_render)


def _run_render(args) -> int:
    from posematcher.data.generate import render_training_set

    s = render_training_set(args.objects, args.out, views=args.views, size=args.size, span_px=args.span,
                            inplane_jitter_deg=args.inplane_jitter, seed=args.seed, limit=args.limit,
                            rgb_ext=".png" if args.png else ".jpg", progress=not args.no_progress,
                            overwrite=args.overwrite, log=lambda m: print(m, file=sys.stderr))
    print(f"wrote {s['frames']} frames of {sum(s['objects'].values())} objects ({s['objects']}) to {args.out} "
          f"in {s['seconds']} s" + (f"; skipped {len(s['skipped'])}" if s["skipped"] else ""))
    return 0


# ----------------------------------------------------------------------------------------- make-benchmark

def add_make_benchmark(sub) -> None:
    p = sub.add_parser("make-benchmark", help="write the fixed one-shot benchmark (BOP format)",
                       description="Writes the fixed, deterministic one-shot benchmark of the held-out objects: "
                                   "train = reference views (templates), test = queries with "
                                   "test_targets_bop19.json and a detections JSON.")
    p.add_argument("name", choices=["hope"], help="benchmark (hope: the 13 held-out HOPE scans)")
    p.add_argument("--out", required=True, help="output dataset folder")
    p.add_argument("--seed", type=int, default=2023, help="fixed seed (default 2023; keep it for comparable runs)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_run_make_benchmark)


def _run_make_benchmark(args) -> int:
    from posematcher.data.generate import make_hope_benchmark

    s = make_hope_benchmark(args.out, seed=args.seed, progress=not args.no_progress, overwrite=args.overwrite)
    n = len(s["objects"])
    print(f"wrote the HOPE benchmark to {args.out}: {n} objects x ({s['refs_per_object']} references + "
          f"{s['queries_per_object']} queries) in {s['seconds']} s; annotations sha256 {s['annotations_sha256'][:16]}")
    return 0


# -------------------------------------------------------------------------------------------------- train

def add_train(sub) -> None:
    from posematcher.train.cli import register

    register(sub)


def add_train_summary(sub) -> None:
    from posematcher.train.cli import register_summary

    register_summary(sub)


SUBCOMMANDS: list[Callable] = [add_render, add_make_benchmark, add_train, add_train_summary]


def build_parser() -> argparse.ArgumentParser:
    from posematcher import __version__

    ap = argparse.ArgumentParser(prog="posematcher", description="PoseMatcher: one-shot 6D object pose estimation")
    ap.add_argument("--version", action="version", version=f"posematcher {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    for add in SUBCOMMANDS:
        add(sub)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if getattr(args, "func", None) is None:
        ap.print_help(sys.stderr)
        return 2
    try:
        return int(args.func(args) or 0)
    except (ValueError, TypeError, FileNotFoundError, ImportError) as exc:
        msg = " ".join(str(exc).split()) or type(exc).__name__
        print(f"posematcher {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"posematcher {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
