#!/usr/bin/env bash
# Wheel smoke test (`make test` runs it after pytest): builds the wheel, installs it into a virtual environment of
# its own and runs the installed `posematcher` CLI end to end from a temporary folder outside the source tree
# (a tiny procedural BOP set -> build-template -> estimate one query -> evaluate).
#
#   scripts/wheel_smoke.sh [PYTHON]     PYTHON: the dev venv's interpreter (default .venv/bin/python); it builds the
#                                       wheel with its scikit-build-core/pybind11 (--no-build-isolation: no download)
#
# The smoke venv (build/wheel_smoke/venv) is created with the wheel's dependencies resolved by pip from the
# machine's configured indexes (as `make venv` installs requirements.txt, torch==2.13.0 included) -- never with
# --system-site-packages.  A fresh install takes ~2 minutes here, so the venv is kept while the wheel's declared
# requirements (Requires-Dist) and the interpreter are unchanged; the freshly built wheel itself is reinstalled on
# every run, and `pip check` confirms its dependencies are met.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
PY="${1:-$ROOT/.venv/bin/python}"
[ -x "$PY" ] || { echo "wheel_smoke: no python at $PY" >&2; exit 2; }
PY="$(cd "$(dirname "$PY")" && pwd)/$(basename "$PY")"
OUTDIR="$ROOT/build/wheel"
SMOKE="$ROOT/build/wheel_smoke"
VENV="$SMOKE/venv"
# Nothing of the source tree on sys.path (the Makefile exports PYTHONPATH=$(CURDIR)), no sanitizer core.
unset PYTHONPATH POSEMATCHER_CORE
export POSEMATCHER_REQUIRE_CORE=1
t0=$SECONDS

echo "wheel_smoke: building the wheel"
rm -f "$OUTDIR"/posematcher-*.whl
(cd "$ROOT" && "$PY" -m pip wheel . --no-deps --no-build-isolation -q -w "$OUTDIR")
WHEEL="$(ls "$OUTDIR"/posematcher-*.whl)"

# The key of the smoke venv: the wheel's requirements and the interpreter's version.
KEY="$("$PY" - "$WHEEL" <<'EOF'
import hashlib, sys, zipfile
with zipfile.ZipFile(sys.argv[1]) as z:
    meta = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))
    reqs = sorted(l for l in z.read(meta).decode().splitlines() if l.startswith(("Requires-Dist:", "Requires-Python:")))
print(hashlib.sha256("\n".join(reqs + [sys.version]).encode()).hexdigest())
EOF
)"
if [ "$(cat "$SMOKE/venv.key" 2>/dev/null)" != "$KEY" ] || [ ! -x "$VENV/bin/python" ]; then
  echo "wheel_smoke: new venv $VENV (the wheel and its dependencies from the configured indexes)"
  rm -rf "$VENV" "$SMOKE/venv.key"
  mkdir -p "$SMOKE"
  "$PY" -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q "$WHEEL"
  echo "$KEY" > "$SMOKE/venv.key"
else
  echo "wheel_smoke: reusing $VENV (same requirements); reinstalling the wheel"
  "$VENV/bin/python" -m pip install -q --no-deps --force-reinstall "$WHEEL"
fi
"$VENV/bin/python" -m pip check

WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
cd "$WORK"
VPY="$VENV/bin/python"
CLI="$VENV/bin/posematcher"

# The installed package, with its compiled core, and nothing from the source tree.
"$VPY" - "$ROOT" <<'EOF'
import os, sys
import posematcher, posematcher.ops as ops
root = os.path.realpath(sys.argv[1])
f = os.path.realpath(posematcher.__file__)
site = os.path.realpath(os.path.join(sys.prefix, "lib"))
assert f.startswith(site + os.sep), f"posematcher imported from {f}, not from the smoke venv"
assert ops.HAS_CORE, "the wheel's posematcher._core did not load"
# the wheel carries the kernels for every x86-64 level and loads the best this CPU runs (no -march=native module)
import glob
from posematcher.ops.cpu import ISA_LEVELS, isa_levels
pkg = os.path.dirname(f)
have = sorted(os.path.basename(p).split(".")[0] for p in glob.glob(os.path.join(pkg, "_core*.so")))
assert have == sorted(f"_core_{lv}" for lv in ISA_LEVELS), f"the wheel's kernel modules: {have}"
assert ops.CORE_ISA == isa_levels()[0], f"loaded {ops.CORE_ISA}, this CPU runs {isa_levels()}"
core = os.path.realpath(ops._core.core.__file__)
assert core.startswith(site + os.sep), f"posematcher._core loaded from {core}, not from the smoke venv"
bad = [p for p in sys.path if p and os.path.realpath(p) in (root, os.path.join(root, "posematcher"))]
assert not bad and os.path.realpath(os.getcwd()) != root, f"source tree on sys.path: {bad}"
print("wheel_smoke: posematcher", f, "core", os.path.basename(ops._core.core.__file__), "isa", ops.CORE_ISA)
EOF

"$VPY" -c "
from posematcher.eval.synthetic import make_synthetic_benchmark, textured_box
make_synthetic_benchmark([textured_box()], 'bop', n_refs=12, n_queries=2, size=(160, 120), seed=0)
"
"$CLI" build-template --bop bop --obj-id 1 --out obj1.safetensors --points 1024 --no-progress --threads 1
K="$("$VPY" -c "
import json; k = json.load(open('bop/test/000001/scene_camera.json'))['0']['cam_K']
print(','.join(str(k[i]) for i in (0, 4, 2, 5)))")"
"$CLI" estimate --template obj1.safetensors --image bop/test/000001/rgb/000000.png --K "$K" --threads 1 \
  --out pose.json >/dev/null
"$CLI" evaluate --bop bop --out results --points 1024 --no-progress --threads 1 >/dev/null
"$VPY" - <<'EOF'
import json
pose = json.load(open("pose.json"))
assert {"R", "t", "score", "n_matches", "reason"} <= set(pose), pose
assert (pose["R"] is None) == (pose["t"] is None), pose
summary = json.load(open("results/summary.json"))
print("wheel_smoke: estimate n_matches", pose["n_matches"], "| evaluate summary keys", sorted(summary)[:6])
EOF
for f in results.md results.csv queries.csv rates.png; do
  [ -s "results/$f" ] || { echo "wheel_smoke: evaluate wrote no results/$f" >&2; exit 1; }
done
echo "wheel_smoke: OK in $((SECONDS - t0)) s"
