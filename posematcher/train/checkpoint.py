"""Training checkpoints: one safetensors file per checkpoint, written atomically, the last N kept.

``RUN_DIR/checkpoints/step_000001234.safetensors`` holds

* tensors ``model.<name>`` (the model's state dict), ``optim.<param id>.<key>`` (the optimiser's per-parameter
  state), ``rng.<rank>.torch`` / ``rng.<rank>.numpy`` / ``rng.<rank>.cuda`` (RNG states of every rank);
* metadata ``"format"`` = :data:`FORMAT` and ``"state"``, a JSON object: the training position (``step``,
  ``epoch``, ``epoch_step`` = optimiser steps done in that epoch, i.e. the sampler position), the scheduler's
  ``state_dict``, the optimiser's param groups and non-tensor state, the Python/NumPy RNG scalars, the run's
  config and any extra values.

Nothing is ever unpickled (safetensors and JSON only).  A checkpoint is written atomically
(:func:`posematcher.fileio.atomic_write`: a hidden temporary file in the same directory, fsync'ed, renamed with
:func:`os.replace`): a crash while writing leaves at worst a stray temporary file, which is never taken for a
checkpoint and is deleted by the next save.

Example:
    >>> import tempfile, torch
    >>> d = tempfile.mkdtemp()
    >>> m = torch.nn.Linear(2, 2)
    >>> p = save_checkpoint(d, 7, m.state_dict(), {"state": {}, "param_groups": []}, {"epoch": 0})
    >>> ck = load_checkpoint(latest_checkpoint(d))
    >>> ck.step, torch.equal(ck.model["weight"], m.weight)
    (7, True)
"""
from __future__ import annotations

import json
import os
import random
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..fileio import atomic_write

__all__ = ["FORMAT", "Checkpoint", "save_checkpoint", "load_checkpoint", "latest_checkpoint", "list_checkpoints",
           "capture_rng", "restore_rng", "rng_to_json", "rng_from_json", "checkpoint_path"]

FORMAT = "posematcher-train-checkpoint/1"
_NAME = re.compile(r"^step_(\d{9})\.safetensors$")


@dataclass
class Checkpoint:
    """A loaded checkpoint: ``model`` and ``optimizer`` state dicts, ``rng`` (per rank), ``state`` (the JSON)."""
    path: Path
    step: int
    model: dict[str, torch.Tensor]
    optimizer: dict[str, Any]
    rng: dict[int, dict[str, Any]]
    state: dict[str, Any]


def checkpoint_path(ckpt_dir: str | Path, step: int) -> Path:
    return Path(ckpt_dir) / f"step_{int(step):09d}.safetensors"


def list_checkpoints(ckpt_dir: str | Path) -> list[tuple[int, Path]]:
    """``(step, path)`` of the complete checkpoints in ``ckpt_dir``, ascending (temporary files are ignored)."""
    d = Path(ckpt_dir)
    if not d.is_dir():
        return []
    out = [(int(m.group(1)), d / n) for n in os.listdir(d) if (m := _NAME.match(n))]
    return sorted(out)


# ---- RNG states ------------------------------------------------------------------------------------------------
def capture_rng() -> dict[str, Any]:
    """This process's RNG states: torch CPU (and CUDA when initialised) as tensors, NumPy's global state and
    Python's ``random`` as JSON-able values."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    ver, internal, gauss_next = random.getstate()
    out: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
        "numpy_meta": [str(name), int(pos), int(has_gauss), float(cached)],
        "python": [int(ver), list(internal), gauss_next],
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        out["cuda"] = torch.cuda.get_rng_state()
    return out


def restore_rng(state: dict[str, Any]) -> None:
    """Inverse of :func:`capture_rng`."""
    torch.set_rng_state(state["torch"].to(torch.uint8))
    name, pos, has_gauss, cached = state["numpy_meta"]
    np.random.set_state((name, state["numpy"].numpy().astype(np.uint32), int(pos), int(has_gauss), float(cached)))
    ver, internal, gauss_next = state["python"]
    random.setstate((int(ver), tuple(int(x) for x in internal), gauss_next))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state(state["cuda"].to(torch.uint8))


def rng_to_json(state: dict[str, Any]) -> dict[str, Any]:
    """A :func:`capture_rng` state as plain JSON (tensors as int lists), e.g. to gather it from other ranks."""
    return {k: (v.tolist() if isinstance(v, torch.Tensor) else v) for k, v in state.items()}


def rng_from_json(state: dict[str, Any]) -> dict[str, Any]:
    """Inverse of :func:`rng_to_json`."""
    out = dict(state)
    for k, dt in (("torch", torch.uint8), ("cuda", torch.uint8), ("numpy", torch.int64)):
        if k in out and not isinstance(out[k], torch.Tensor):
            out[k] = torch.tensor(out[k], dtype=dt)
    return out


# ---- save / load ---------------------------------------------------------------------------------------------
def _tensor(v: torch.Tensor, seen: set[int]) -> torch.Tensor:
    v = v.detach().cpu().contiguous()
    key = v.untyped_storage().data_ptr() if v.numel() else -1
    if key in seen:  # safetensors refuses shared storage (tied weights): store a copy
        v = v.clone()
    elif key != -1:
        seen.add(key)
    return v


def save_checkpoint(ckpt_dir: str | Path, step: int, model_state: dict[str, torch.Tensor],
                    optimizer_state: dict[str, Any], state: dict[str, Any],
                    rng: dict[int, dict[str, Any]] | None = None, keep_last: int = 0) -> Path:
    """Writes checkpoint ``step`` atomically, then deletes all but the newest ``keep_last`` (0 = keep all) and
    any stray temporary files.

    Args:
        ckpt_dir: the checkpoint directory (created).
        step: optimiser steps done.
        model_state: ``model.state_dict()``.
        optimizer_state: ``optimizer.state_dict()``.
        state: JSON-able training state (position, scheduler, config, ...).
        rng: ``{rank: capture_rng()}`` (default: this process as rank 0).
        keep_last: retention.

    Returns:
        The checkpoint's path.
    """
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise ValueError(f"step: expected an int >= 0, got {step!r}")
    if isinstance(keep_last, bool) or not isinstance(keep_last, int) or keep_last < 0:
        raise ValueError(f"keep_last: expected an int >= 0, got {keep_last!r}")
    rng = {0: capture_rng()} if rng is None else rng
    seen: set[int] = set()
    tensors: dict[str, torch.Tensor] = {}
    for k, v in model_state.items():
        if not isinstance(v, torch.Tensor):
            raise TypeError(f"model_state[{k!r}]: expected a tensor, got {type(v).__name__}")
        tensors[f"model.{k}"] = _tensor(v, seen)
    optim_scalars: dict[str, dict[str, Any]] = {}
    for pid, pstate in optimizer_state.get("state", {}).items():
        for k, v in pstate.items():
            if isinstance(v, torch.Tensor):
                tensors[f"optim.{int(pid)}.{k}"] = _tensor(v, seen)
            else:
                optim_scalars.setdefault(str(int(pid)), {})[k] = v
    rng_json: dict[str, Any] = {}
    for r, s in rng.items():
        for k in ("torch", "numpy", "cuda"):
            if k in s:
                tensors[f"rng.{int(r)}.{k}"] = _tensor(s[k], seen)
        rng_json[str(int(r))] = {"numpy_meta": s["numpy_meta"], "python": s["python"]}
    meta = {
        "step": int(step),
        "optim_param_groups": optimizer_state.get("param_groups", []),
        "optim_scalars": optim_scalars,
        "rng": rng_json,
        **state,
    }
    metadata = {"format": FORMAT, "state": json.dumps(meta)}

    from safetensors.torch import save_file

    d = Path(ckpt_dir)
    path = checkpoint_path(d, step)
    atomic_write(path, lambda p: save_file(tensors, str(p), metadata=metadata))
    for n in os.listdir(d):  # stray temporary files of a killed writer (a single writer per run directory)
        if n.startswith(".step_") and ".tmp-" in n:
            try:
                (d / n).unlink()
            except FileNotFoundError:
                pass
    if keep_last:
        for _, old in list_checkpoints(d)[:-keep_last]:
            try:
                old.unlink()
            except FileNotFoundError:
                pass
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Reads a checkpoint written by :func:`save_checkpoint` (safetensors + JSON only; no pickle)."""
    from safetensors import safe_open
    from safetensors.torch import load_file

    p = Path(path)
    if not p.is_file():
        raise ValueError(f"checkpoint: no such file {str(p)!r}")
    try:
        with safe_open(str(p), framework="pt") as fh:
            md = fh.metadata() or {}
        tensors = load_file(str(p), device=str(map_location))
    except Exception as e:  # safetensors raises its own error types on truncated or foreign files
        raise ValueError(f"checkpoint: {str(p)!r} is not a readable safetensors file ({e})") from None
    if md.get("format") != FORMAT:
        raise ValueError(f"checkpoint: {str(p)!r} is not a posematcher training checkpoint "
                         f"(format {md.get('format')!r}, expected {FORMAT!r})")
    state = json.loads(md["state"])
    model = {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}
    ostate: dict[int, dict[str, Any]] = {}
    for k, v in tensors.items():
        if k.startswith("optim."):
            _, pid, name = k.split(".", 2)
            ostate.setdefault(int(pid), {})[name] = v
    for pid, d in state.pop("optim_scalars").items():
        ostate.setdefault(int(pid), {}).update(d)
    groups = state.pop("optim_param_groups")
    for g in groups:
        if isinstance(g.get("betas"), list):
            g["betas"] = tuple(g["betas"])
    rng: dict[int, dict[str, Any]] = {}
    for r, js in state.pop("rng").items():
        s = dict(js)
        for k in ("torch", "numpy", "cuda"):
            if f"rng.{r}.{k}" in tensors:
                s[k] = tensors[f"rng.{r}.{k}"]
        rng[int(r)] = s
    return Checkpoint(path=p, step=int(state["step"]), model=model,
                      optimizer={"state": ostate, "param_groups": groups}, rng=rng, state=state)


def latest_checkpoint(ckpt_dir: str | Path) -> Path | None:
    """The newest complete checkpoint in ``ckpt_dir`` that reads back, or None."""
    for _, p in reversed(list_checkpoints(ckpt_dir)):
        try:
            from safetensors import safe_open

            with safe_open(str(p), framework="pt") as fh:
                if (fh.metadata() or {}).get("format") == FORMAT:
                    return p
        except Exception:
            continue
    return None
