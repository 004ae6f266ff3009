"""Where the network's weights come from: the shipped file, a safetensors path, or a seeded random initialisation.

``weights`` everywhere in :mod:`posematcher.pose` and the CLI means:

* ``None``: the shipped weights :data:`DEFAULT_WEIGHTS` (``posematcher/weights/cpu_xfeat_ft.safetensors``) when the
  file is present; otherwise a seeded random initialisation of the ``cpu_small`` preset, with a one-line notice
  (:data:`NO_WEIGHTS_NOTICE`) through ``warnings`` (poses are then meaningless, but every stage runs).
* ``"random"``: the seeded random initialisation, without the notice.
* a path: a safetensors file written by :meth:`PoseMatcher.save_weights` (its config is read from the file).

The random initialisation is seeded (``seed``, default 0) inside :func:`torch.random.fork_rng`, so a template
built with random weights and an estimator created later get identical networks, and the global torch RNG is
untouched.  :func:`weights_id` names the weights (``sha256:<16 hex>`` of the file's tensors -- names, dtypes,
shapes and data, not its metadata, so recording other inference settings keeps it -- or
``random:<preset>:<seed>``); a :class:`~posematcher.pose.Template` records it, and the estimator refuses a template
built with other weights.

Example:
    >>> model, wid = load_model("random", preset="cpu_small")
    >>> wid
    'random:cpu_small:0'
"""
from __future__ import annotations

import dataclasses
import hashlib
import warnings
from pathlib import Path
from typing import Any, Mapping

__all__ = ["DEFAULT_WEIGHTS", "NO_WEIGHTS_NOTICE", "INFERENCE_FIELDS", "resolve_weights", "weights_id", "load_model",
           "apply_overrides", "config_of_weights", "record_inference_settings"]

DEFAULT_WEIGHTS = Path(__file__).resolve().parent.parent / "weights" / "cpu_xfeat_ft.safetensors"
NO_WEIGHTS_NOTICE = (f"no trained weights at {DEFAULT_WEIGHTS} (the file is missing): using a seeded random "
                     f"initialisation of the cpu_small network, so poses will be essentially random; train with "
                     f"`posematcher train` and pass --weights FILE (or copy it there)")

# Config fields that only change inference (pruning amount, match threshold, refined set size); their home is
# the model config, next to the training-only ones (PoseMatcherConfig.weights_layout).
from ..model.config import INFERENCE_FIELDS  # noqa: E402  (re-exported)



def resolve_weights(weights: str | Path | None) -> Path | None:
    """The weights file to load (None = random initialisation).  ``None`` -> :data:`DEFAULT_WEIGHTS` if present
    (else random, with :data:`NO_WEIGHTS_NOTICE`); ``"random"`` -> random; a path must exist (ValueError)."""
    if weights is None:
        if DEFAULT_WEIGHTS.is_file():
            return DEFAULT_WEIGHTS
        warnings.warn(NO_WEIGHTS_NOTICE, UserWarning, stacklevel=3)
        return None
    if isinstance(weights, str) and weights == "random":
        return None
    if not isinstance(weights, (str, Path)):
        raise TypeError(f"weights: expected None, 'random' or a path to a .safetensors file, got "
                        f"{type(weights).__name__}")
    p = Path(weights)
    if not p.is_file():
        raise ValueError(f"weights: no such file {str(p)!r} (expected a .safetensors file from "
                         f"PoseMatcher.save_weights, 'random', or nothing for the shipped weights)")
    return p


def _tensors_sha256(path: Path) -> str:
    """sha256 of a safetensors file without its ``__metadata__``: the tensor index (names, dtypes, shapes,
    offsets; canonical JSON) and the data buffer (the format: 8-byte little-endian header length, JSON header,
    data)."""
    import json

    with open(path, "rb") as fh:
        head = fh.read(8)
        n = int.from_bytes(head, "little") if len(head) == 8 else -1
        try:
            if not 0 < n <= 100_000_000:                   # the safetensors format's header limit
                raise ValueError("bad header length")
            header = json.loads(fh.read(n))
            if not isinstance(header, dict):
                raise ValueError("header is not an object")
        except ValueError as exc:
            raise ValueError(f"weights: {str(path)!r} is not a readable safetensors file ({exc})") from None
        header.pop("__metadata__", None)
        h = hashlib.sha256(json.dumps(header, sort_keys=True, separators=(",", ":")).encode())
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def weights_id(path: Path | None, preset: str = "cpu_small", seed: int = 0) -> str:
    """``sha256:<first 16 hex digits>`` of a weights file's tensors (:func:`_tensors_sha256`: its metadata --
    network config, recorded inference settings -- left out), or ``random:<preset>:<seed>``."""
    return f"random:{preset}:{int(seed)}" if path is None else f"sha256:{_tensors_sha256(Path(path))[:16]}"


def config_of_weights(path: Path):
    """The :class:`PoseMatcherConfig` stored in a weights file's metadata (ValueError if it has none)."""
    from safetensors import safe_open

    from ..model.config import PoseMatcherConfig

    try:
        with safe_open(str(path), framework="pt") as fh:
            meta = fh.metadata() or {}
    except Exception as exc:  # safetensors raises its own error types on a corrupt header
        raise ValueError(f"weights: {str(path)!r} is not a readable safetensors file ({exc})") from None
    if "config" not in meta:
        raise ValueError(f"weights: {str(path)!r} has no 'config' in its safetensors metadata (expected a file "
                         f"written by PoseMatcher.save_weights)")
    return PoseMatcherConfig.from_json(meta["config"])


def apply_overrides(cfg, overrides: Mapping[str, Mapping[str, Any]] | None):
    """A new config with ``overrides`` ({"transformer": {"prune_keep": (0.3, 0.3)}, ...}) applied (nested
    :func:`dataclasses.replace`; the input config is not touched)."""
    if not overrides:
        return cfg
    changes = {}
    for part, fields in overrides.items():
        if not hasattr(cfg, part) or not dataclasses.is_dataclass(getattr(cfg, part)):
            raise ValueError(f"overrides: unknown config part {part!r}; expected one of "
                             f"{[f.name for f in dataclasses.fields(cfg) if f.name != 'name']}")
        sub = getattr(cfg, part)
        names = {f.name for f in dataclasses.fields(sub)}
        bad = set(fields) - names
        if bad:
            raise ValueError(f"overrides: unknown fields {sorted(bad)} of {part} (expected {sorted(names)})")
        changes[part] = dataclasses.replace(sub, **fields)
    return dataclasses.replace(cfg, **changes)


def load_model(weights: str | Path | None = None, preset: str = "cpu_small", use_kernels: bool = True,
               overrides: Mapping[str, Mapping[str, Any]] | None = None, seed: int = 0, config=None):
    """Builds the network in eval mode and returns ``(model, weights_id)``.

    Args:
        weights: see the module docstring.
        preset: preset of a random initialisation (ignored when a weights file gives its config).
        use_kernels: the C++ kernel path (``backend="auto"``) or the pure-torch references.
        overrides: config changes, e.g. ``{"backbone": {"grayscale": True}}``.  Architecture changes must match
            the weights file (ValueError otherwise: such weights must be trained that way); the
            :data:`INFERENCE_FIELDS` may differ freely.
        seed: seed of the random initialisation.
        config: a full :class:`PoseMatcherConfig` to use instead of ``preset`` (random initialisation) or to
            check against the file's.
    """
    import torch

    from ..model import build_model
    from ..model.config import PoseMatcherConfig

    path = resolve_weights(weights)
    if path is None:
        base = config if config is not None else PoseMatcherConfig.preset(preset)
        cfg = apply_overrides(base, overrides)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(seed))
            model = build_model(cfg, use_kernels=use_kernels)
        return model.eval(), weights_id(None, cfg.name, seed)
    saved = config_of_weights(path)
    cfg = apply_overrides(saved if config is None else config, overrides)
    if cfg.weights_layout() != saved.weights_layout():
        raise ValueError(f"weights: {str(path)!r} was trained with config {saved.to_dict()}; the requested network "
                         f"{cfg.to_dict()} differs in architecture (grayscale input, layer type, 2D fine matcher "
                         f"or sizes need weights trained that way)")
    from safetensors.torch import load_file

    model = build_model(cfg, use_kernels=use_kernels, pretrained=False)  # the file has every weight
    try:
        model.load_state_dict(load_file(str(path)), strict=True)
    except RuntimeError as exc:
        raise ValueError(f"weights: {str(path)!r} does not fit the network: {str(exc).splitlines()[0]}") from None
    model.inference = _metadata(path).get("inference", {})
    return model.eval(), weights_id(path)


def _metadata(path: Path) -> dict[str, Any]:
    """The safetensors metadata of a weights file, its JSON values decoded (``config``, ``inference``)."""
    import json

    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as fh:
        meta = fh.metadata() or {}
    out: dict[str, Any] = dict(meta)
    if "inference" in meta:
        try:
            out["inference"] = json.loads(meta["inference"])
        except json.JSONDecodeError as exc:
            raise ValueError(f"weights: {str(path)!r} has malformed 'inference' metadata ({exc})") from None
    return out


def record_inference_settings(src: str | Path, dst: str | Path, settings: Mapping[str, Any],
                              match_threshold: float | None = None) -> Path:
    """Writes a copy of the weights file ``src`` to ``dst`` with ``settings`` (keys of
    :func:`~posematcher.pose.config.recorded_keys`, values checked by their settings class, merged over the ones
    ``src`` records) as its inference settings and, when given,
    ``match_threshold`` as the network config's coarse threshold (an inference field).  The tensors are
    unchanged, and so is :func:`weights_id`: templates built with ``src`` stay valid (unless the new settings
    change how a template is built: ``template_*``)."""
    import json

    from safetensors.torch import load_file, save_file

    path = resolve_weights(src)
    if path is None:
        raise ValueError(f"src: expected a weights file, got {src!r}")
    from .config import check_overrides, recorded_keys

    keys = recorded_keys()
    bad = set(settings) - set(keys)
    if bad:
        raise ValueError(f"settings: unknown keys {sorted(bad)} (expected some of {sorted(keys)})")
    settings = {k: check_overrides(keys[k][0], {keys[k][1]: v}, "settings")[keys[k][1]] for k, v in settings.items()}
    meta = _metadata(path)
    cfg = config_of_weights(path)
    if match_threshold is not None:
        if not 0 <= float(match_threshold) < 1:
            raise ValueError(f"match_threshold: expected a confidence in [0, 1), got {match_threshold!r}")
        cfg = apply_overrides(cfg, {"coarse": {"threshold": float(match_threshold)}})
    inf = {**meta.get("inference", {}), **{k: (list(v) if isinstance(v, tuple) else v) for k, v in settings.items()}}
    out = {k: v for k, v in meta.items() if k not in ("config", "inference")}
    out.update(config=cfg.to_json(indent=None), inference=json.dumps(inf, sort_keys=True))
    tensors = load_file(str(path))
    dst = Path(dst)
    tmp = dst.with_name(dst.name + ".tmp")
    save_file(tensors, str(tmp), metadata=out)
    tmp.replace(dst)
    return dst
