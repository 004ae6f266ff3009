"""Malformed-argument generator for the linear_attention / io_attention bindings (tests only).

Each call starts from a valid argument list and applies one or more mutations, every one of which makes the call
invalid on its own (so each generated call must raise TypeError or ValueError).
"""
from __future__ import annotations

import numpy as np

# Floating tensor arguments of each binding: name -> shape, built from the dims; masks separately.
# Dims: B, L (queries / image N), S (keys / object M), H, D, Dv.


def _shapes_la_fwd(B, L, S, H, D, Dv):
    return {"q": (B, L, H, D), "k": (B, S, H, D), "v": (B, S, H, Dv)}, {"q_mask": (B, L), "kv_mask": (B, S)}


def _shapes_la_bwd(B, L, S, H, D, Dv):
    t, m = _shapes_la_fwd(B, L, S, H, D, Dv)
    t.update(out=(B, L, H, Dv), kv=(B, H, D, Dv + 1), grad_out=(B, L, H, Dv))
    return t, m


def _shapes_io_fwd(B, N, M, H, D, Dv):
    t = {"q_i": (B, N, H, D), "k_i": (B, N, H, D), "v_i": (B, N, H, Dv),
         "q_o": (B, M, H, D), "k_o": (B, M, H, D), "v_o": (B, M, H, Dv)}
    return t, {"mask_i": (B, N), "mask_o": (B, M)}


def _shapes_io_bwd(B, N, M, H, D, Dv):
    t, m = _shapes_io_fwd(B, N, M, H, D, Dv)
    t.update(self_i=(B, N, H, Dv), cross_i=(B, N, H, Dv), self_o=(B, M, H, Dv), cross_o=(B, M, H, Dv),
             kv_i=(B, H, D, Dv + 1), kv_o=(B, H, D, Dv + 1),
             g_self_i=(B, N, H, Dv), g_cross_i=(B, N, H, Dv), g_self_o=(B, M, H, Dv), g_cross_o=(B, M, H, Dv))
    return t, m


SPECS = {
    "linear_attention_fwd": (_shapes_la_fwd, ["q", "k", "v", "q_mask", "kv_mask"]),
    "linear_attention_bwd": (_shapes_la_bwd, ["q", "k", "v", "q_mask", "kv_mask", "out", "kv", "grad_out"]),
    "io_attention_fwd": (_shapes_io_fwd, ["q_i", "k_i", "v_i", "q_o", "k_o", "v_o", "mask_i", "mask_o"]),
    "io_attention_bwd": (_shapes_io_bwd, ["q_i", "k_i", "v_i", "q_o", "k_o", "v_o", "mask_i", "mask_o", "self_i",
                                          "cross_i", "self_o", "cross_o", "kv_i", "kv_o", "g_self_i", "g_cross_i",
                                          "g_self_o", "g_cross_o"]),
}
OPTIONAL = {"g_self_i", "g_cross_i", "g_self_o", "g_cross_o"}  # None is valid for these


def _pick(rng: np.random.Generator, options: list):
    return options[int(rng.integers(len(options)))]


def valid_args(fn: str, rng: np.random.Generator) -> dict:
    shapes, order = SPECS[fn]
    dims = tuple(int(rng.integers(1, hi)) for hi in (3, 6, 6, 3, 5, 5))  # B, L|N, S|M, H, D, Dv
    tshapes, mshapes = shapes(*dims)
    dtype = _pick(rng, [np.float32, np.float64])
    args = {}
    for name in order:
        if name in mshapes:
            args[name] = rng.random(mshapes[name]) < 0.7 if rng.random() < 0.7 else None
        elif name in OPTIONAL and rng.random() < 0.3:
            args[name] = None
        else:
            args[name] = rng.standard_normal(tshapes[name]).astype(dtype)
    args["eps"] = 1e-6
    args["num_threads"] = int(rng.integers(0, 3))
    return args


def _dims_of(fn: str, args: dict):
    """(B, L, S, H, D, Dv) of the (possibly already mutated) call, from its first tensors."""
    first = ("q", "k", "v") if fn.startswith("linear") else ("q_i", "q_o", "v_i")
    ts = [args[n] for n in first]
    if not all(isinstance(t, np.ndarray) and t.ndim == 4 for t in ts):
        return 1, 1, 1, 1, 1, 1
    q, kq, v = ts
    return q.shape[0], q.shape[1], kq.shape[1], q.shape[2], q.shape[3], v.shape[3]


# (binding, tensor, axis) whose change alone keeps the call valid (the dim is defined by that tensor)
_FREE_AXES = {("linear_attention_fwd", "q", 1), ("linear_attention_fwd", "v", 3)}


def _mutate(fn: str, args: dict, rng: np.random.Generator, used: set) -> str:
    """Applies one mutation that on its own makes the call invalid (to a tensor not in `used`, so that a second
    mutation cannot undo the first); returns its description."""
    shapes, order = SPECS[fn]
    floats = [n for n in order if isinstance(args.get(n), np.ndarray) and args[n].dtype != bool and n not in used]
    if not floats:
        args["eps"] = -1.0
        return "eps"
    masks = [n for n in order if "mask" in n]
    kind = _pick(rng, ["type", "dtype", "ndim", "shape", "nonfinite", "noncontig", "byteswap", "misaligned",
                       "mask", "eps", "threads", "zero_head", "none"])
    name = _pick(rng, floats)
    used.add(name)
    a = args[name]
    if kind == "type":
        args[name] = _pick(rng, [a.tolist(), 3.0, "x", (1, 2), object(), {"a": 1}])
        return f"{name}: python object"
    if kind == "dtype":
        other = np.float64 if a.dtype == np.float32 else np.float32
        dt = _pick(rng, [np.int32, np.int64, np.float16, np.complex64, np.uint8, np.bool_, other])
        args[name] = a.astype(dt)  # a float dtype differing from the others': TypeError as well
        return f"{name}: dtype {np.dtype(dt)}"
    if kind == "ndim":
        args[name] = a[None] if rng.random() < 0.5 else a.reshape(a.shape[:-2] + (a.shape[-2] * a.shape[-1],))
        return f"{name}: ndim"
    if kind == "shape":
        axis = int(rng.integers(0, a.ndim))
        if (fn, name, axis) in _FREE_AXES:
            axis = 0 if a.shape[0] >= 1 and len(floats) > 1 else axis
        shape = list(a.shape)
        shape[axis] += int(rng.integers(1, 3))
        args[name] = rng.standard_normal(shape).astype(a.dtype)
        if (fn, name, axis) in _FREE_AXES:  # still free (single tensor left): break the dtype instead
            args[name] = args[name].astype(np.int32)
        return f"{name}: shape axis {axis}"
    if kind == "nonfinite" and a.size == 0:  # nothing to poison in an empty array
        args[name] = a.tolist()
        return f"{name}: python object"
    if kind == "nonfinite":
        b = a.copy()
        b.flat[int(rng.integers(0, b.size))] = _pick(rng, [np.nan, np.inf, -np.inf])
        args[name] = b
        return f"{name}: NaN/Inf"
    if kind == "noncontig":
        shape = list(a.shape)
        shape[-1] *= 2
        b = rng.standard_normal(shape).astype(a.dtype)[..., ::2]
        args[name] = b if not b.flags.c_contiguous else a.astype(np.int32)  # last dim 1 stays contiguous
        return f"{name}: non-contiguous"
    if kind == "byteswap":
        args[name] = a.astype(a.dtype.newbyteorder(">"))
        return f"{name}: big-endian"
    if kind == "misaligned":
        raw = np.zeros(a.nbytes + 1, np.uint8)
        b = np.frombuffer(raw.data, dtype=a.dtype, count=a.size, offset=1).reshape(a.shape)
        b[...] = a
        args[name] = b
        return f"{name}: misaligned"
    if kind == "mask":
        m = _pick(rng, masks)
        used.add(m)
        B, L, S = _dims_of(fn, args)[:3]
        shape = (B, L) if m in ("q_mask", "mask_i") else (B, S)
        choice = int(rng.integers(0, 5))
        if choice == 0:
            args[m] = np.ones(shape, np.uint8)
        elif choice == 1:
            args[m] = np.ones((shape[0], shape[1] + 1), bool)
        elif choice == 2:
            args[m] = np.ones(shape + (1,), bool)
        elif choice == 3:
            args[m] = np.ones(shape, np.float32)
        else:
            b = np.ones((shape[0], 2 * shape[1]), bool)[:, ::2]
            args[m] = b if not b.flags.c_contiguous else np.ones(shape, np.int8)
        return f"{m}: bad mask"
    if kind == "eps":
        args["eps"] = _pick(rng, [0.0, -1.0, -0.0, float("nan"), float("inf"), "1e-6", None, [1e-6]])
        return "eps"
    if kind == "threads":
        args["num_threads"] = _pick(rng, [1.5, "2", None, 2**70, 10**6, [1]])
        return "num_threads"
    if kind == "zero_head":  # H = 0, or D = 0, or Dv = 0 consistently everywhere: refused
        B, L, S, H, D, Dv = _dims_of(fn, args)
        axis = int(rng.integers(0, 3))
        dims = (B, L, S, 0 if axis == 0 else H, 0 if axis == 1 else D, 0 if axis == 2 else Dv)
        tshapes = shapes(*dims)[0]
        dt = args[floats[0]].dtype if args[floats[0]].dtype in (np.float32, np.float64) else np.float32
        for n in floats:
            shp = list(tshapes[n])
            if n in ("kv", "kv_i", "kv_o") and axis == 2:
                shp[3] = 1  # Dv + 1
            args[n] = np.zeros(shp, dt)
        return "zero H/D/Dv"
    # none: a required tensor replaced by None
    args[_pick(rng, [n for n in floats if n not in OPTIONAL] or floats)] = None
    return "None"


def malformed_calls(fn: str, n: int, seed: int = 0):
    """Yields (description, args dict) for n malformed calls of binding `fn`."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        args = valid_args(fn, rng)
        used: set = set()
        desc = [_mutate(fn, args, rng, used) for _ in range(int(rng.integers(1, 3)))]
        yield "; ".join(desc), args
