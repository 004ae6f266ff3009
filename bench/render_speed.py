#!/usr/bin/env python
"""Renderer speed at 640x480 (ms/frame): a standalone script, not a kernel-vs-reference case (there is no
meaningful reference renderer to compare against), so it is not named ``bm_*.py`` and run_all does not collect it.

    python bench/render_speed.py [--frames 50] [--size 640x480] [--json FILE]

Per mesh: ``render`` = draw + read back RGB, depth and mask (random pose and light each frame); ``+background`` adds
a random background (BackgroundSampler, composited outside the mask); ``+write`` adds writing the frame as BOP files
(JPEG rgb, uint16 PNG depth, PNG masks, JSON). Meshes: a 20k-face procedural icosphere (always), and when the
optional packages are installed the HOPE popcorn scan (18k faces, 2048^2 texture), a YCB shape and a random_urdfs
shape. Prints the medians; the GL renderer string says which driver ran (llvmpipe = CPU).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--json", help="write the records to this file")
    args = ap.parse_args(argv)
    W, H = (int(x) for x in args.size.split("x"))

    import trimesh

    from posematcher.data.bop import BopWriter
    from posematcher.data.generate import default_K
    from posematcher.data.geometry import random_rotation
    from posematcher.data.objects import MissingObjectSource, ObjectModel, load_object, select
    from posematcher.data.render import BackgroundSampler, Renderer, gl_context, random_light

    meshes = [ObjectModel.from_trimesh(trimesh.creation.icosphere(5, 60.0), "procedural/icosphere")]
    for spec in ("hope/popcorn", "ycb/011_banana", "random_urdfs/000"):
        try:
            meshes += [load_object(r) for r in select(spec)]
        except (MissingObjectSource, ValueError, FileNotFoundError) as exc:
            print(f"# skipping {spec}: {exc}", file=sys.stderr)
    ctx = gl_context()
    print(f"# {ctx.info['GL_RENDERER']} | {ctx.info['GL_VERSION']} | {W}x{H} | {args.frames} frames | "
          f"{os.cpu_count()} CPUs (LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS', 'default')})")
    K = default_K(W, H)
    r = Renderer(W, H)
    bg = BackgroundSampler()
    for i in range(len(bg.materials)):      # decode the material images once (not timed)
        bg.material(i)
    rng = np.random.default_rng(0)
    records = []
    with tempfile.TemporaryDirectory() as tmp:
        writer = BopWriter(tmp, "train_pbr")
        for obj in meshes:
            z = 572.4 * obj.diameter / 250.0
            poses = [(random_rotation(rng), np.array([0.0, 0.0, z])) for _ in range(args.frames)]
            lights = [random_light(rng) for _ in range(args.frames)]
            r.render(obj, K, *poses[0])                    # upload (not timed)
            times = {"render": [], "+background": [], "+write": []}
            for i, (R, t) in enumerate(poses):
                t0 = time.perf_counter()
                out = r.render(obj, K, R, t, lights[i])
                t1 = time.perf_counter()
                b = bg.sample(rng, H, W)
                img = np.where(out.mask[..., None], out.rgb, b)
                t2 = time.perf_counter()
                writer.add_frame(1, i, img, out.depth, K, [(1, R, t, out.mask)])
                t3 = time.perf_counter()
                times["render"].append(t1 - t0)
                times["+background"].append(t2 - t0)
                times["+write"].append(t3 - t0)
            writer.end_scene()
            rec = {"mesh": obj.name, "faces": int(len(obj.faces)), "texture": obj.texture_mode,
                   **{k: 1e3 * statistics.median(v) for k, v in times.items()}}
            records.append(rec)
            r.release()
    print("| mesh | faces | texture | render ms | +background ms | +write ms |")
    print("|---|---|---|---|---|---|")
    for rec in records:
        print(f"| {rec['mesh']} | {rec['faces']} | {rec['texture']} | {rec['render']:.1f} | "
              f"{rec['+background']:.1f} | {rec['+write']:.1f} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"renderer": ctx.info["GL_RENDERER"], "size": [W, H],
                                               "records": records}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
