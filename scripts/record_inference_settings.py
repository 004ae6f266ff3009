#!/usr/bin/env python
"""Records the inference settings chosen on the validation objects in a weights file's metadata, so that
`PoseEstimator`, `build-template`, `evaluate`, `estimate` and `demo` default to them.

From the repository root, with the package installed or ``PYTHONPATH=.`` (the checkout's package):

    PYTHONPATH=. python scripts/record_inference_settings.py WEIGHTS OUT --set crop_size=192 \
        --set rotations=0,90,180,270 --match-threshold 0.05

Keys: posematcher.pose.config.recorded_keys() (the EstimatorConfig and TemplateConfig fields the weights record:
crop_size, crop_pad, refine, retrieval_views, rotations, ..., template_points, template_crop, template_rotations);
the values are checked by those classes.
"""
from __future__ import annotations

import argparse


def _value(key: str, text: str):
    import dataclasses

    from posematcher.pose.config import recorded_keys

    keys = recorded_keys()
    if key not in keys:
        raise SystemExit(f"--set {key}: unknown key (expected one of {sorted(keys)})")
    cls, name = keys[key]
    d = next(f.default for f in dataclasses.fields(cls) if f.name == name)
    if isinstance(d, tuple):
        return () if text.lower() == "none" else tuple(float(x) for x in text.split(","))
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
