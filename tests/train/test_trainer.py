import math
import signal

import pytest
import torch

from posematcher.train import RunLockedError, Trainer, TrainConfig, latest_checkpoint, list_checkpoints
from posematcher.train.logger import read_csv
from tests.train.toy import ToyDataset, ToyModel, toy_loss, toy_validate


@pytest.fixture
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _cfg(tmp_path, **kw):
    base = dict(model="toy", out=str(tmp_path), epochs=3, batch_size=4, progress=False, threads=1, ckpt_every=0,
                val_every=1, seed=7, keep_last=2)
    return TrainConfig(**{**base, **kw})


def _trainer(cfg, init_seed=None, loss=toy_loss, n=24):
    torch.manual_seed(cfg.seed if init_seed is None else init_seed)
    return Trainer(cfg, ToyModel(), ToyDataset(n), loss, val_set=ToyDataset(8, seed=1), validate_fn=toy_validate,
                   summary_every_s=-1)


def _params(tr):
    return {k: v.clone() for k, v in tr.model.state_dict().items()}


class TestFit:
    def test_smoke_logs_and_schedule(self, tmp_path, one_thread):
        tr = _trainer(_cfg(tmp_path, warmup=0.25))
        res = tr.fit()
        assert res == {**res, "step": 18, "epoch": 3, "total_steps": 18, "finished": True}
        rows = read_csv(tmp_path / "log.csv")
        assert [int(r["step"]) for r in rows] == list(range(1, 19))
        assert {"loss", "loss_abs", "lr", "grad_norm", "samples_per_s", "hours"} <= set(rows[0])
        lrs = [float(r["lr"]) for r in rows]
        peak = 1e-4 * 4 / 8
        assert max(lrs) == pytest.approx(peak) and lrs.index(max(lrs)) == round(0.25 * 18)
        assert lrs[0] == pytest.approx(peak / (round(0.25 * 18) + 1))
        assert float(rows[-1]["loss"]) < float(rows[0]["loss"])
        val = read_csv(tmp_path / "val.csv")
        assert [int(r["epoch"]) for r in val] == [0, 1, 2] and 0 <= float(val[-1]["val_within_0.5"]) <= 1
        assert (tmp_path / "config.json").is_file() and (tmp_path / "weights.safetensors").is_file()
        assert TrainConfig.from_json(tmp_path / "config.json") == tr.cfg
        assert [s for s, _ in list_checkpoints(tmp_path / "checkpoints")] == [12, 18]  # epoch ends, last 2 kept

    @pytest.mark.parametrize("workers", [0, 1])
    def test_resume_is_bitwise_exact(self, tmp_path, one_thread, workers):
        """Stop mid-epoch, resume in a fresh Trainer (other init): every later loss and the final weights are
        bit-identical to the uninterrupted run's (fp32, 1 thread)."""
        ref = _trainer(_cfg(tmp_path / "ref", num_workers=workers))
        ref.fit()
        cfg = _cfg(tmp_path / "run", num_workers=workers)
        first = _trainer(cfg)
        assert first.fit(stop_at_step=8)["finished"] is False
        assert latest_checkpoint(tmp_path / "run" / "checkpoints").name == "step_000000008.safetensors"
        second = _trainer(cfg, init_seed=123)
        res = second.fit(resume=True)
        assert res["finished"] and second.history[0]["step"] == 9
        a, b = read_csv(tmp_path / "ref" / "log.csv"), read_csv(tmp_path / "run" / "log.csv")
        assert [r["step"] for r in b] == [str(s) for s in range(1, 19)]
        assert [r["loss"] for r in a] == [r["loss"] for r in b]  # repr(float) strings: bitwise equal
        assert second.history[0]["loss"] == float(a[8]["loss"])  # the next step's loss
        pa, pb = _params(ref), _params(second)
        assert all(torch.equal(pa[k], pb[k]) for k in pa)
        assert read_csv(tmp_path / "ref" / "val.csv") == read_csv(tmp_path / "run" / "val.csv")

    def test_resume_checks(self, tmp_path, one_thread):
        cfg = _cfg(tmp_path)
        _trainer(cfg).fit(stop_at_step=3)
        with pytest.raises(ValueError, match="already holds checkpoints"):
            _trainer(cfg).fit()
        with pytest.raises(ValueError, match=r"different \['lr'\]"):
            _trainer(cfg.replace(lr=2e-4)).fit(resume=True)
        res = _trainer(cfg.replace(num_workers=0, keep_last=5, progress=False)).fit(resume=True, stop_at_step=5)
        assert res["step"] == 5
        fresh = _cfg(tmp_path / "fresh")
        assert _trainer(fresh).fit(resume=True, stop_at_step=2)["step"] == 2  # --resume on an empty dir starts

    def test_run_dir_lock(self, tmp_path):
        cfg = _cfg(tmp_path)
        holder = _trainer(cfg)
        holder._lock()
        try:
            with pytest.raises(RunLockedError, match="another process"):
                _trainer(cfg).fit()
        finally:
            holder._unlock()

    def test_signal_checkpoints_and_stops(self, tmp_path, one_thread):
        calls = []

        def loss(pred, batch):
            calls.append(1)
            if len(calls) == 5:
                signal.raise_signal(signal.SIGTERM)
            return toy_loss(pred, batch)

        res = _trainer(_cfg(tmp_path), loss=loss).fit()
        assert res["step"] == 5 and not res["finished"]
        assert latest_checkpoint(tmp_path / "checkpoints").name == "step_000000005.safetensors"
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL

    def test_non_finite_loss_skips_the_update(self, tmp_path, one_thread):
        calls = []

        def loss(pred, batch):
            calls.append(1)
            out = toy_loss(pred, batch)
            if len(calls) == 3:
                out["loss"] = out["loss"] * float("nan")
            return out

        tr = _trainer(_cfg(tmp_path, epochs=1), loss=loss)
        seen = []
        step = tr.train_step

        def spy(batch):
            before = _params(tr)
            row = step(batch)
            seen.append((row, all(torch.equal(before[k], v) for k, v in _params(tr).items())))
            return row

        tr.train_step = spy
        tr.fit()
        assert [s[1] for s in seen] == [False, False, True, False, False, False]
        assert seen[2][0]["skipped"] == 1.0 and tr.skipped_steps == 1

    @pytest.mark.parametrize("use_kernels", [True, False])
    def test_nan_batch_is_skipped_on_both_paths(self, tmp_path, one_thread, use_kernels):
        """A NaN image: the ops raise their non-finite-input ValueError in the forward (the C++ kernels' input
        check; on the torch path the pruning's NaN-score check); the step makes no update (weights and BatchNorm
        statistics unchanged), counts in skipped_steps, and training goes on."""
        from posematcher.model import build_model
        from posematcher.train import PoseMatcherLoss
        from tests.factories import model_batch, tiny_model_config

        samples = [{k: v[0] for k, v in model_batch(B=1, seed=i).items()} for i in range(6)]
        samples[3]["image"][0, 5, 5] = float("nan")
        torch.manual_seed(0)
        model = build_model(tiny_model_config(), use_kernels=use_kernels)
        errors, steps = [], []
        forward = model.forward

        def spy_forward(batch):
            try:
                return forward(batch)
            except ValueError as exc:
                errors.append(str(exc))
                raise

        model.forward = spy_forward
        cfg = _cfg(tmp_path, model="cpu_small", epochs=1, batch_size=2, val_every=0, warmup=0.0)
        tr = Trainer(cfg, model, samples, PoseMatcherLoss(), summary_every_s=-1)
        step = tr.train_step

        def spy_step(batch):
            before = _params(tr)
            row = step(batch)
            nan_batch = bool(torch.isnan(batch["image"]).any())
            steps.append((nan_batch, row, all(torch.equal(before[k], v) for k, v in _params(tr).items())))
            return row

        tr.train_step = spy_step
        res = tr.fit()
        assert res["finished"] and res["step"] == 3 and tr.skipped_steps == 1
        assert sorted(s[0] for s in steps) == [False, False, True]
        for nan_batch, row, unchanged in steps:
            assert unchanged == nan_batch and row["skipped"] == float(nan_batch)
            assert math.isfinite(row["loss"]) != nan_batch
        assert len(errors) == 1 and "contains NaN" in errors[0]
        rows = read_csv(tmp_path / "log.csv")
        assert [int(r["skipped"]) for r in rows] == [int(s[0]) for s in steps]

    def test_other_value_errors_still_raise(self, tmp_path, one_thread):
        def loss(pred, batch):
            raise ValueError("pred: a bug, not a NaN")

        with pytest.raises(ValueError, match="a bug"):
            _trainer(_cfg(tmp_path, epochs=1), loss=loss).fit()

    def test_bf16_and_max_steps(self, tmp_path, one_thread):
        tr = _trainer(_cfg(tmp_path, precision="bf16", max_steps=7, channels_last=True))
        res = tr.fit()
        assert res["step"] == 7 and res["total_steps"] == 7 and res["finished"]
        rows = read_csv(tmp_path / "log.csv")
        assert all(math.isfinite(float(r["loss"])) for r in rows)
        assert float(rows[-1]["lr"]) < float(rows[0]["lr"]) * 2

    def test_grad_clip_bounds_the_gradient(self, tmp_path, one_thread):
        tr = _trainer(_cfg(tmp_path, grad_clip=1e-3, epochs=1))
        norms = []

        def pre_step(opt, args, kwargs):
            norms.append(float(torch.cat([p.grad.flatten() for g in opt.param_groups for p in g["params"]]).norm()))

        tr.optimizer.register_step_pre_hook(pre_step)
        tr.fit()
        assert norms and max(norms) <= 1e-3 * (1 + 1e-4)
        assert min(float(r["grad_norm"]) for r in read_csv(tmp_path / "log.csv")) > 1e-3  # logged before clipping

    def test_exceptions(self, tmp_path):
        with pytest.raises(TypeError, match="config"):
            Trainer({"out": "x"}, ToyModel(), ToyDataset(), toy_loss)
        with pytest.raises(ValueError, match="out"):
            Trainer(TrainConfig(), ToyModel(), ToyDataset(), toy_loss)
        with pytest.raises(ValueError, match="batch_size"):
            Trainer(_cfg(tmp_path, batch_size=64), ToyModel(), ToyDataset(8), toy_loss)
        tr = _trainer(_cfg(tmp_path), loss=lambda p, b: {"total": p["y"].mean()})
        with pytest.raises(TypeError, match="loss_fn"):
            tr.fit()
