#!/usr/bin/env python
"""A copy of a one-shot BOP benchmark whose query backgrounds are procedural only: the same poses, object pixels,
lights and detections, every background pixel (depth 0) replaced by a ``BackgroundSampler(materials=())`` sample
(fractal noise, patterns, solid colours; no texture image of any package). The reference split and the models are
symlinks to the source's, so cached templates of the source serve the copy once their ``source.dataset`` names it.

It bounds what a network gained from having seen the LIBERO texture images (also the HOPE benchmark's query
backgrounds) in its training backgrounds (docs/training.md).

From the repository root, with the package installed or ``PYTHONPATH=.`` (the checkout's package):

    PYTHONPATH=. python scripts/swap_backgrounds.py SRC_BENCHMARK OUT [--seed 7]
"""
from __future__ import annotations

import argparse
import shutil
from pathlib import Path


def main(argv=None) -> int:
    import cv2
    import numpy as np

    from posematcher.data.render import BackgroundSampler

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("src")
    ap.add_argument("out")
    ap.add_argument("--seed", type=int, default=7)
    a = ap.parse_args(argv)
    src, dst = Path(a.src), Path(a.out)
    if not (src / "test").is_dir():
        raise SystemExit(f"src: {src} has no test split")
    dst.mkdir(parents=True, exist_ok=True)
    for name in ("train", "models"):
        if not (dst / name).exists():
            (dst / name).symlink_to((src / name).resolve())
    for f in src.iterdir():
        if f.is_file():
            shutil.copy(f, dst / f.name)
    bg = BackgroundSampler(materials=())
    for scene in sorted((src / "test").iterdir()):
        out = dst / "test" / scene.name
        shutil.copytree(scene, out, dirs_exist_ok=True)
        for rgb_p in sorted((scene / "rgb").glob("*.png")):
            im = cv2.imread(str(rgb_p), cv2.IMREAD_COLOR)
            depth = cv2.imread(str(scene / "depth" / rgb_p.name), cv2.IMREAD_UNCHANGED)
            rng = np.random.default_rng([int(scene.name), int(rgb_p.stem), a.seed])
            back = bg.sample(rng, im.shape[0], im.shape[1])[:, :, ::-1]
            keep = (depth > 0)[..., None]
            cv2.imwrite(str(out / "rgb" / rgb_p.name), np.where(keep, im, back).astype(np.uint8))
    print(dst)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
