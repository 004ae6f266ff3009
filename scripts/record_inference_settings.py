#!/usr/bin/env python
"""Records the inference settings chosen on the validation objects in a weights file's metadata, so that
`PoseEstimator`, `build-template`, `evaluate`, `estimate` and `demo` default to them.

    python scripts/record_inference_settings.py WEIGHTS OUT --set crop_size=192 --set rotations=0,90,180,270 \
        --match-threshold 0.05

Keys: those of posematcher.pose.weights.INFERENCE_DEFAULTS (crop_size, crop_pad, refine, retrieval_views, rotation_candidates,
rotations, first_pass_points, first_pass_layers, corr_window, corr_temperature, depth_calibration, template_crop, template_crop_pad, template_points,
template_rotations).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def _value(key: str, text: str):
    from posematcher.pose.weights import INFERENCE_DEFAULTS

    if key not in INFERENCE_DEFAULTS:
        raise SystemExit(f"--set {key}: unknown key (expected one of {sorted(INFERENCE_DEFAULTS)})")
    d = INFERENCE_DEFAULTS[key]
    if isinstance(d, tuple):
        return tuple(float(x) for x in text.split(","))
    return type(d)(text)


def main(argv=None) -> int:
    from posematcher.pose.weights import record_inference_settings

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("weights")
    ap.add_argument("out")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--match-threshold", type=float, default=None)
    a = ap.parse_args(argv)
    settings = {}
    for item in a.set:
        k, v = item.split("=", 1)
        settings[k.strip()] = _value(k.strip(), v.strip())
    print(record_inference_settings(a.weights, a.out, settings, a.match_threshold))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
