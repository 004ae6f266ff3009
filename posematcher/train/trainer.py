"""The training loop: AdamW + warm-up/cosine schedule, gradient clipping, fp32/bf16, DDP, validation, exact resume.

:class:`Trainer` is generic: it takes a model, a map-style training dataset whose items collate into the model's
input dict, and a loss ``loss_fn(pred, batch) -> {"loss": tensor, ...}`` (or a tensor).  The ``posematcher
train`` command builds these from the PoseMatcher model, its losses and the three-view dataset
(:mod:`posematcher.train.build`).

Run directory ``RUN_DIR``:

* ``config.json`` - the :class:`TrainConfig` of the run;
* ``checkpoints/step_*.safetensors`` - the last ``keep_last`` checkpoints (:mod:`posematcher.train.checkpoint`);
* ``weights.safetensors`` - the latest model weights alone (``build_model(weights=...)`` reads it);
* ``log.csv`` - one row per ``log_every`` steps (step, epoch, lr, loss and its parts, grad norm, samples/s,
  hours); ``val.csv`` - one row per validation; TensorBoard events under ``tb/`` when tensorboard is installed;
* ``summary.json`` + ``loss_curve.png`` (:mod:`posematcher.train.summary`), refreshed at each epoch end.

Exact resumption: the data order is a function of ``(seed, epoch)`` (:class:`ResumableDistributedSampler`),
each sample's randomness a function of ``(seed, epoch, index)`` (:class:`SeededDataset`), and a checkpoint holds
the model, optimiser, scheduler, every rank's RNG states and the position in the epoch; a resumed run therefore
takes the same steps as an uninterrupted one (bitwise in fp32 with a fixed thread count).
"""
from __future__ import annotations

import contextlib
import fcntl
import math
import os
import signal
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn
from torch.utils.data import DataLoader, Dataset, Subset

from ..fileio import atomic_write, atomic_write_text
from ..ops import is_non_finite_error
from ..ops.cpu import resolve_precision
from .checkpoint import (capture_rng, latest_checkpoint, list_checkpoints, load_checkpoint,
                         restore_rng, rng_from_json, rng_to_json, save_checkpoint)
from .config import RESUME_MUTABLE, TrainConfig
from .distributed import DistInfo, all_gather_json, all_reduce_sum, barrier, broadcast_flag, init_distributed
from .logger import CSVLogger, TensorBoardLogger
from .sampler import ResumableDistributedSampler, SeededDataset, seeded_rng
from .schedule import WarmupCosine

__all__ = ["Trainer", "LossFn", "ValidateFn", "RunLockedError"]

LossFn = Callable[[Mapping[str, Any], Mapping[str, Any]], "dict[str, torch.Tensor] | torch.Tensor"]
# validate_fn(model, batches, device, autocast_dtype) -> {name: (numerator, denominator)}
ValidateFn = Callable[..., "dict[str, tuple[float, float]]"]


class RunLockedError(ValueError):
    """Another live process trains in this run directory."""


def _to_device(x: Any, device: torch.device, channels_last: bool = False) -> Any:
    if isinstance(x, torch.Tensor):
        x = x.to(device, non_blocking=True)
        if channels_last and x.dim() == 4 and x.is_floating_point():
            x = x.contiguous(memory_format=torch.channels_last)
        return x
    if isinstance(x, Mapping):
        return {k: _to_device(v, device, channels_last) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(_to_device(v, device, channels_last) for v in x)
    return x


def _to_float32(x: Any) -> Any:
    if isinstance(x, torch.Tensor):
        return x.float() if x.is_floating_point() and x.dtype != torch.float32 else x
    if isinstance(x, Mapping):
        return {k: _to_float32(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(_to_float32(v) for v in x)
    return x


def _param_groups(model: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """Weight decay on matrices and convolution kernels; none on biases and normalisation parameters (1-D)."""
    decay, no_decay = [], []
    for _, p in model.named_parameters():
        if p.requires_grad:
            (decay if p.dim() > 1 else no_decay).append(p)
    groups = [{"params": decay, "weight_decay": weight_decay}]
    if no_decay:
        groups.append({"params": no_decay, "weight_decay": 0.0})
    return groups


class Trainer:
    """Trains ``model`` on ``train_set`` with ``loss_fn`` as ``config`` says; see the module docstring.

    Args:
        config: the run's :class:`TrainConfig` (``config.out`` is the run directory).
        model: the network (moved to the device; wrapped in DistributedDataParallel under torchrun).
        train_set: map-style dataset of samples that ``collate_fn`` batches into the model's input dict.
        loss_fn: ``loss_fn(pred, batch)`` -> dict with a scalar ``"loss"`` (other scalars are logged) or a tensor.
        val_set: held-out samples for the per-epoch validation (None = no validation).
        validate_fn: ``validate_fn(model, batches, device, autocast_dtype)`` -> ``{name: (num, den)}`` sums (the
            reported metric is ``num / den`` over all ranks); default
            :func:`posematcher.train.validate.validate_posematcher` (needs PoseMatcher outputs).
        collate_fn: DataLoader collate function (default: torch's ``default_collate``).
        dist: the process layout (default: :func:`init_distributed` from torchrun's environment).
        summary_every_s: refresh ``summary.json`` / ``loss_curve.png`` at an epoch end when this many seconds
            passed since the last refresh (always at the end of :meth:`fit`; < 0 = never).

    Example:
        >>> import tempfile
        >>> from torch.utils.data import TensorDataset
        >>> ds = [{"x": torch.randn(3), "y": torch.randn(1)} for _ in range(8)]
        >>> model = torch.nn.Linear(3, 1)
        >>> loss = lambda pred, b: {"loss": ((pred - b["y"]) ** 2).mean()}
        >>> class M(torch.nn.Module):
        ...     def __init__(self): super().__init__(); self.lin = model
        ...     def forward(self, b): return self.lin(b["x"])
        >>> cfg = TrainConfig(out=tempfile.mkdtemp(), epochs=2, batch_size=4, progress=False, val_every=0)
        >>> Trainer(cfg, M(), ds, loss).fit()["step"]
        4
    """

    def __init__(self, config: TrainConfig, model: nn.Module, train_set: Dataset, loss_fn: LossFn,
                 val_set: Dataset | None = None, validate_fn: ValidateFn | None = None,
                 collate_fn: Callable | None = None, dist: DistInfo | None = None,
                 summary_every_s: float = 300.0) -> None:
        if not isinstance(config, TrainConfig):
            raise TypeError(f"config: expected a TrainConfig, got {type(config).__name__}")
        if not isinstance(model, nn.Module):
            raise TypeError(f"model: expected a torch.nn.Module, got {type(model).__name__}")
        if not config.out:
            raise ValueError("out: expected the run directory (config.out), got ''")
        if not callable(loss_fn):
            raise TypeError(f"loss_fn: expected a callable (pred, batch) -> dict, got {type(loss_fn).__name__}")
        self.cfg = config
        self.dist = dist if dist is not None else init_distributed(config.device)
        self.device = self.dist.device
        self.run_dir = Path(config.out)
        self.ckpt_dir = self.run_dir / "checkpoints"
        self.train_set, self.val_set = train_set, val_set
        self.loss_fn = loss_fn
        if validate_fn is None:
            from .validate import validate_posematcher

            validate_fn = lambda m, b, d, a: validate_posematcher(  # noqa: E731
                m, b, d, None, config.pnp_reproj_px, config.pnp_iterations, autocast_dtype=a)
        self.validate_fn = validate_fn
        self.collate_fn = collate_fn
        self.summary_every_s = float(summary_every_s)
        self._last_summary = -math.inf
        if config.threads:
            torch.set_num_threads(config.threads)

        self.model = model.to(self.device)
        if config.channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)
        self.net: nn.Module = self.model
        if self.dist.distributed:
            self.net = nn.parallel.DistributedDataParallel(
                self.model, device_ids=[self.device] if self.device.type == "cuda" else None,
                find_unused_parameters=config.find_unused_parameters)
        self.optimizer = torch.optim.AdamW(_param_groups(self.model, config.weight_decay),
                                           lr=config.peak_lr(self.dist.world_size), betas=config.betas)
        self.sampler = ResumableDistributedSampler(train_set, num_replicas=self.dist.world_size,
                                                   rank=self.dist.rank, seed=config.seed, shuffle=True,
                                                   drop_last=True)
        self.steps_per_epoch = self.sampler.num_samples // config.batch_size
        if self.steps_per_epoch < 1:
            raise ValueError(f"batch_size: {config.batch_size} per process is larger than the "
                             f"{self.sampler.num_samples} training samples of a process per epoch")
        full = config.epochs * self.steps_per_epoch
        self.total_steps = min(full, config.max_steps) if config.max_steps else full
        self.scheduler = WarmupCosine(self.optimizer, self.total_steps, config.warmup, config.min_lr_ratio)
        self.precision = resolve_precision(config.precision)
        self.autocast_dtype = torch.bfloat16 if self.precision == "bf16" else None

        self.step = 0
        self.epoch = 0
        self.epoch_step = 0
        self.train_seconds = 0.0
        self.samples_seen = 0
        self.skipped_steps = 0
        self._loss_keys: tuple[str, ...] = ("loss",)   # the loss keys of the last completed step
        self.history: list[dict[str, float]] = []  # this process's logged rows of the current fit()
        self._stop_signal: int | None = None
        self._lock_fh = None
        self._log: CSVLogger | None = None
        self._val_log: CSVLogger | None = None
        self._tb: TensorBoardLogger | None = None

    # ---- run directory -------------------------------------------------------------------------------------
    def _lock(self) -> None:
        """An exclusive flock on ``RUN_DIR/.lock`` (released by the OS when the process dies)."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        fh = open(self.run_dir / ".lock", "a+")
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.close()
            raise RunLockedError(f"out: another process is training in {str(self.run_dir)!r}") from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"{os.getpid()}\n")
        fh.flush()
        self._lock_fh = fh

    def _unlock(self) -> None:
        if self._lock_fh is not None:
            self._lock_fh.close()
            self._lock_fh = None

    def _prepare_run_dir(self, resume: bool) -> int | None:
        """Checks the run directory against ``resume``; returns the step to resume from (None = fresh)."""
        have = bool(list_checkpoints(self.ckpt_dir))
        cfg_path = self.run_dir / "config.json"
        if not resume:
            if have:
                raise ValueError(f"out: {str(self.run_dir)!r} already holds checkpoints; pass --resume to continue "
                                 f"that run or choose a new --out")
            return None
        if not have:
            return None  # --resume on a fresh directory starts the run
        if cfg_path.is_file():
            saved = TrainConfig.from_json(cfg_path)
            diff = [k for k in TrainConfig.field_names()
                    if k not in RESUME_MUTABLE and getattr(saved, k) != getattr(self.cfg, k)]
            if diff:
                raise ValueError(f"config: resuming {str(self.run_dir)!r} with different {diff} (saved "
                                 f"{[getattr(saved, k) for k in diff]}, given {[getattr(self.cfg, k) for k in diff]}); "
                                 f"only {sorted(RESUME_MUTABLE)} may change on resume")
        return 0

    # ---- checkpoints ---------------------------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        return {"epoch": self.epoch, "epoch_step": self.epoch_step, "total_steps": self.total_steps,
                "steps_per_epoch": self.steps_per_epoch, "world_size": self.dist.world_size,
                "train_seconds": self.train_seconds, "samples_seen": self.samples_seen,
                "skipped_steps": self.skipped_steps, "scheduler": self.scheduler.state_dict(),
                "config": self.cfg.to_dict()}

    def save(self) -> Path | None:
        """Writes a checkpoint of the current step (rank 0; every rank must call it: RNG states are gathered)."""
        rngs = all_gather_json(rng_to_json(capture_rng()), self.dist)
        path = None
        if self.dist.is_main:
            path = save_checkpoint(self.ckpt_dir, self.step, self.model.state_dict(), self.optimizer.state_dict(),
                                   self.state(), {r: rng_from_json(s) for r, s in enumerate(rngs)},
                                   keep_last=self.cfg.keep_last)
            self._export_weights()
        self._last_save = time.monotonic()
        barrier(self.dist)
        return path

    def _export_weights(self) -> None:
        def write(tmp: Path) -> None:
            if hasattr(self.model, "save_weights"):
                self.model.save_weights(tmp)
            else:
                from safetensors.torch import save_file

                save_file({k: v.detach().cpu().contiguous().clone() for k, v in self.model.state_dict().items()},
                          str(tmp))

        atomic_write(self.run_dir / "weights.safetensors", write)

    def load(self, path: str | Path) -> None:
        """Restores model, optimiser, scheduler, position and this rank's RNG states from a checkpoint."""
        ck = load_checkpoint(path)
        st = ck.state
        if st["steps_per_epoch"] != self.steps_per_epoch or st["total_steps"] != self.total_steps:
            raise ValueError(f"checkpoint: {str(path)!r} was written for {st['steps_per_epoch']} steps/epoch and "
                             f"{st['total_steps']} total steps; this run has {self.steps_per_epoch} and "
                             f"{self.total_steps} (different data, batch size or world size)")
        self.model.load_state_dict(ck.model)
        self.optimizer.load_state_dict(ck.optimizer)
        self.scheduler.load_state_dict(st["scheduler"])
        self.step, self.epoch, self.epoch_step = ck.step, int(st["epoch"]), int(st["epoch_step"])
        self.train_seconds = float(st["train_seconds"])
        self.samples_seen = int(st["samples_seen"])
        self.skipped_steps = int(st["skipped_steps"])
        if self.dist.rank in ck.rng and int(st["world_size"]) == self.dist.world_size:
            restore_rng(ck.rng[self.dist.rank])
        else:  # a different world size: a fresh, still deterministic stream per rank
            torch.manual_seed(self.cfg.seed + 1_000_003 * self.dist.rank + self.step)

    # ---- one step ------------------------------------------------------------------------------------------
    def train_step(self, batch: Mapping[str, Any]) -> dict[str, float]:
        """Forward, loss, backward, clip, AdamW step and scheduler step on one batch; returns scalars.

        A non-finite step -- the ops' ValueError for NaN / Inf inputs during the forward or the loss (the C++
        kernels check their inputs), a non-finite loss, or a non-finite gradient norm -- makes no update: it is
        counted in ``skipped_steps`` (the row's ``skipped`` is 1 and its losses NaN where the forward failed),
        and the scheduler still steps.  The model's buffers (BatchNorm statistics, which a NaN forward poisons) are
        restored as they were before the step.  Under DDP the ranks agree on skipping before the backward."""
        self.net.train()
        batch = _to_device(batch, self.device, self.cfg.channels_last)
        buffers = [(b, b.detach().clone()) for b in self.model.buffers()]
        losses: dict[str, Any] | None = None
        try:
            with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.autocast_dtype is not None):
                pred = self.net(batch)
            if self.autocast_dtype is not None:
                pred = _to_float32(pred)
            out = self.loss_fn(pred, batch)
        except ValueError as exc:
            if not is_non_finite_error(exc):
                raise
        else:
            losses = {"loss": out} if isinstance(out, torch.Tensor) else dict(out)
            if "loss" not in losses or not isinstance(losses["loss"], torch.Tensor) or losses["loss"].numel() != 1:
                raise TypeError("loss_fn: expected a scalar tensor or a dict with a scalar tensor 'loss'")
        lr = self.optimizer.param_groups[0]["lr"]
        self.optimizer.zero_grad(set_to_none=True)
        bad = losses is None or not bool(torch.isfinite(losses["loss"].detach()))
        skipped = broadcast_flag(bad, self.dist)  # every rank takes the same branch (the backward all-reduces)
        gnorm = float("nan")
        if not skipped:
            losses["loss"].backward()
            params = [p for g in self.optimizer.param_groups for p in g["params"]]
            clip = self.cfg.grad_clip if self.cfg.grad_clip > 0 else math.inf
            gnorm = float(torch.nn.utils.clip_grad_norm_(params, clip))
            skipped = not math.isfinite(gnorm)  # identical on every rank (gradients are all-reduced)
        if skipped:
            self.optimizer.zero_grad(set_to_none=True)
            with torch.no_grad():
                for b, saved in buffers:
                    b.copy_(saved)
            self.skipped_steps += 1
        else:
            self.optimizer.step()
        del buffers
        self.scheduler.step()
        if losses is None:  # the same keys as a completed step (ranks all-reduce the logged values)
            row = {k: float("nan") for k in self._loss_keys}
        else:
            row = {k: float(v.detach()) for k, v in losses.items() if isinstance(v, torch.Tensor) and v.numel() == 1}
            self._loss_keys = tuple(row)
        row.update(lr=lr, grad_norm=gnorm, skipped=float(skipped))
        return row

    # ---- validation ----------------------------------------------------------------------------------------
    def _val_loader(self) -> DataLoader | None:
        if self.val_set is None or len(self.val_set) == 0:
            return None
        n = len(self.val_set)
        idx = list(range(n))
        if self.cfg.val_max_samples and self.cfg.val_max_samples < n:
            g = torch.Generator().manual_seed(self.cfg.seed)
            idx = sorted(torch.randperm(n, generator=g)[: self.cfg.val_max_samples].tolist())
        idx = idx[self.dist.rank::self.dist.world_size]
        return DataLoader(Subset(SeededDataset(self.val_set, self.cfg.seed), idx), batch_size=self.cfg.val_batch_size,
                          shuffle=False, num_workers=self.cfg.num_workers, collate_fn=self.collate_fn,
                          generator=torch.Generator().manual_seed(self.cfg.seed))

    def validate(self) -> dict[str, float]:
        """One validation pass (all ranks, shards summed); RNG states are left untouched."""
        loader = self._val_loader()
        if loader is None:
            return {}
        with seeded_rng(self.cfg.seed):
            sums = self.validate_fn(self.model, loader, self.device, self.autocast_dtype)
        names = sorted(sums)
        flat = all_reduce_sum([x for k in names for x in sums[k]], self.dist)
        return {k: (flat[2 * i] / flat[2 * i + 1] if flat[2 * i + 1] else float("nan")) for i, k in enumerate(names)}

    # ---- signals -------------------------------------------------------------------------------------------
    @contextlib.contextmanager
    def _signals(self):
        """SIGTERM / SIGINT request a checkpoint and a clean stop at the next step boundary."""
        import threading

        if threading.current_thread() is not threading.main_thread():
            yield
            return
        old = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}

        def handler(signum, frame):
            self._stop_signal = signum

        for s in old:
            signal.signal(s, handler)
        try:
            yield
        finally:
            for s, h in old.items():
                signal.signal(s, h)

    # ---- the loop ------------------------------------------------------------------------------------------
    def fit(self, resume: bool = False, stop_at_step: int | None = None,
            time_limit_s: float | None = None) -> dict[str, Any]:
        """Trains to ``total_steps`` (or stops early with a checkpoint at ``stop_at_step`` / after
        ``time_limit_s`` seconds / on SIGTERM or SIGINT).  ``resume`` continues from the newest checkpoint of
        the run directory.  Returns ``{"step", "epoch", "total_steps", "finished", "val"}``."""
        main = self.dist.is_main
        try:
            # rank 0 checks the run directory; its verdict (or error) reaches every rank, so none waits forever
            verdict: dict[str, Any] = {"resume": False, "error": None}
            if main:
                try:
                    self._lock()
                    verdict["resume"] = self._prepare_run_dir(resume) is not None
                except (ValueError, TypeError) as e:
                    verdict["error"] = [type(e).__name__, str(e)]
            verdict = all_gather_json(verdict, self.dist)[0]
            if verdict["error"] is not None:
                kind, msg = verdict["error"]
                raise {"RunLockedError": RunLockedError, "TypeError": TypeError}.get(kind, ValueError)(msg)
            flag = bool(verdict["resume"])
            if flag:
                path = latest_checkpoint(self.ckpt_dir)
                if path is None:
                    raise ValueError(f"out: no readable checkpoint in {str(self.ckpt_dir)!r}")
                self.load(path)
            if main:
                self.run_dir.mkdir(parents=True, exist_ok=True)
                atomic_write_text(self.run_dir / "config.json", self.cfg.to_json())
                keep = self.step if flag else None
                self._log = CSVLogger(self.run_dir / "log.csv", keep)
                self._val_log = CSVLogger(self.run_dir / "val.csv", keep)
                self._tb = TensorBoardLogger(self.run_dir / "tb")
            with self._signals():
                return self._loop(stop_at_step, time_limit_s)
        finally:
            for lg in (self._log, self._val_log, self._tb):
                if lg is not None:
                    lg.close()
            self._unlock()

    def _loop(self, stop_at_step: int | None, time_limit_s: float | None) -> dict[str, Any]:
        cfg, main = self.cfg, self.dist.is_main
        t_start = time.monotonic()
        self._last_save = t_start
        global_batch = cfg.batch_size * self.dist.world_size
        val: dict[str, float] = {}
        bar = None
        if main and cfg.progress:
            from tqdm import tqdm

            bar = tqdm(total=self.total_steps, initial=self.step, desc="train", unit="step", dynamic_ncols=True,
                       mininterval=1.0, file=sys.stderr)
        stopped = False
        rate = None
        try:
            while self.step < self.total_steps and not stopped:
                self.sampler.set_epoch(self.epoch, start=self.epoch_step * cfg.batch_size)
                loader = DataLoader(SeededDataset(self.train_set, cfg.seed), batch_size=cfg.batch_size,
                                    sampler=self.sampler, num_workers=cfg.num_workers, collate_fn=self.collate_fn,
                                    drop_last=True, pin_memory=self.device.type == "cuda",
                                    persistent_workers=False,
                                    # its own generator: creating the iterator draws the workers' base seed,
                                    # which must not consume the global RNG (a resumed run creates it mid-epoch)
                                    generator=torch.Generator().manual_seed(cfg.seed + 7919 * self.epoch))
                t_prev = time.perf_counter()
                for batch in loader:
                    row = self.train_step(batch)
                    now = time.perf_counter()
                    dt = now - t_prev
                    t_prev = now
                    self.step += 1
                    self.epoch_step += 1
                    self.train_seconds += dt
                    self.samples_seen += global_batch
                    sps = global_batch / dt if dt > 0 else float("nan")
                    rate = sps if rate is None else 0.9 * rate + 0.1 * sps
                    if self.step % cfg.log_every == 0 or self.step == self.total_steps:
                        self._log_step(row, sps)
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix(loss=f"{row['loss']:.4g}", samples_s=f"{rate:.2f}", epoch=self.epoch)
                    elapsed = time.monotonic() - t_start
                    want_stop = (stop_at_step is not None and self.step >= stop_at_step) or (
                        time_limit_s is not None and elapsed >= time_limit_s) or self._stop_signal is not None
                    due = (cfg.ckpt_every and self.step % cfg.ckpt_every == 0) or (
                        cfg.ckpt_minutes and time.monotonic() - self._last_save >= 60 * cfg.ckpt_minutes)
                    if self.dist.distributed:  # every rank must take the same branch
                        want_stop = broadcast_flag(want_stop, self.dist)
                        due = broadcast_flag(bool(due), self.dist)
                    end_of_epoch = self.epoch_step == self.steps_per_epoch
                    if end_of_epoch or self.step >= self.total_steps:
                        break
                    if want_stop:
                        self.save()
                        stopped = True
                        break
                    if due:
                        self.save()
                if stopped:
                    break
                last = self.step >= self.total_steps
                if self.epoch_step == self.steps_per_epoch or last:
                    done_epoch = self.epoch
                    if self.epoch_step == self.steps_per_epoch:
                        self.epoch += 1
                        self.epoch_step = 0
                    if cfg.val_every and ((done_epoch + 1) % cfg.val_every == 0 or last):
                        val = self.validate()
                        if main and val:
                            vrow = {"step": self.step, "epoch": done_epoch, **val}
                            self._val_log.log(vrow)
                            self._tb.log("val", vrow, self.step)
                            if bar is not None:
                                bar.write(f"epoch {done_epoch}: " + ", ".join(f"{k} {v:.4f}" for k, v in val.items()))
                    self.save()
                    if main and 0 <= self.summary_every_s <= time.monotonic() - self._last_summary:
                        self._write_summary()
                    stop_now = (time_limit_s is not None and time.monotonic() - t_start >= time_limit_s) or (
                        stop_at_step is not None and self.step >= stop_at_step) or self._stop_signal is not None
                    if broadcast_flag(stop_now, self.dist) and self.step < self.total_steps:
                        stopped = True
        finally:
            if bar is not None:
                bar.close()
        finished = self.step >= self.total_steps
        if main and self.summary_every_s >= 0:
            self._write_summary()
        return {"step": self.step, "epoch": self.epoch, "total_steps": self.total_steps, "finished": finished,
                "val": val, "samples_per_s": rate}

    def _log_step(self, row: dict[str, float], sps: float) -> None:
        keys = sorted(k for k in row if k not in ("lr", "grad_norm", "skipped"))
        vals = all_reduce_sum([row[k] for k in keys], self.dist)
        mean = {k: v / self.dist.world_size for k, v in zip(keys, vals)}
        full = {"step": self.step, "epoch": self.epoch, "lr": row["lr"], **mean, "grad_norm": row["grad_norm"],
                "skipped": int(row["skipped"]), "samples_per_s": sps, "hours": self.train_seconds / 3600.0}
        self.history.append({k: float(v) for k, v in full.items()})
        if self.dist.is_main:
            self._log.log(full)
            self._tb.log("train", full, self.step)

    def _write_summary(self) -> None:
        self._last_summary = time.monotonic()
        try:
            from .summary import write_summary

            write_summary(self.run_dir)
        except Exception as e:  # a summary (matplotlib) problem must never stop training
            print(f"posematcher train: summary not written ({e})", file=sys.stderr)
