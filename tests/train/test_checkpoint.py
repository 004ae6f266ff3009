import os
import random

import numpy as np
import pytest
import torch

import posematcher.train.checkpoint as ckmod
from posematcher.train.checkpoint import (capture_rng, latest_checkpoint, list_checkpoints, load_checkpoint,
                                          restore_rng, rng_from_json, rng_to_json, save_checkpoint)


def _trained(seed=0):
    torch.manual_seed(seed)
    m = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.LayerNorm(8), torch.nn.Linear(8, 2))
    opt = torch.optim.AdamW(m.parameters(), lr=1e-3)
    for _ in range(3):
        opt.zero_grad()
        m(torch.randn(5, 4)).pow(2).mean().backward()
        opt.step()
    return m, opt


class TestSaveLoad:
    def test_round_trip(self, tmp_path):
        m, opt = _trained()
        p = save_checkpoint(tmp_path, 12, m.state_dict(), opt.state_dict(), {"epoch": 2, "epoch_step": 5})
        assert p.name == "step_000000012.safetensors"
        ck = load_checkpoint(p)
        assert ck.step == 12 and ck.state["epoch"] == 2 and ck.state["epoch_step"] == 5
        for k, v in m.state_dict().items():
            assert torch.equal(ck.model[k], v)
        m2, opt2 = _trained(seed=1)
        m2.load_state_dict(ck.model)
        opt2.load_state_dict(ck.optimizer)
        s1, s2 = opt.state_dict(), opt2.state_dict()
        assert s1["param_groups"] == s2["param_groups"]
        for pid in s1["state"]:
            for k, v in s1["state"][pid].items():
                assert torch.equal(v, s2["state"][pid][k]), (pid, k)
        # the same next update
        x = torch.randn(5, 4)
        for mm, oo in ((m, opt), (m2, opt2)):
            oo.zero_grad()
            mm(x).pow(2).mean().backward()
            oo.step()
        for a, b in zip(m.parameters(), m2.parameters()):
            assert torch.equal(a, b)

    def test_tied_weights(self, tmp_path):
        m = torch.nn.Linear(3, 3)
        sd = {"a": m.weight, "b": m.weight, "c": m.weight[0]}
        ck = load_checkpoint(save_checkpoint(tmp_path, 1, sd, {"state": {}, "param_groups": []}, {}))
        assert torch.equal(ck.model["a"], m.weight) and torch.equal(ck.model["b"], m.weight)
        assert torch.equal(ck.model["c"], m.weight[0])

    def test_rng_states(self, tmp_path):
        random.seed(1), np.random.seed(2), torch.manual_seed(3)
        state = capture_rng()
        want = (random.random(), float(np.random.randn()), float(torch.randn(())))
        path = save_checkpoint(tmp_path, 1, {}, {"state": {}, "param_groups": []}, {},
                               rng={0: state, 1: rng_from_json(rng_to_json(state))})
        random.seed(9), np.random.seed(9), torch.manual_seed(9)
        ck = load_checkpoint(path)
        assert set(ck.rng) == {0, 1}
        for r in (0, 1):
            restore_rng(ck.rng[r])
            assert (random.random(), float(np.random.randn()), float(torch.randn(()))) == want

    def test_file_is_plain_safetensors_with_json_state(self, tmp_path):
        import json

        from safetensors import safe_open

        m, opt = _trained()
        p = save_checkpoint(tmp_path, 3, m.state_dict(), opt.state_dict(), {"epoch": 1})
        with safe_open(str(p), framework="pt") as fh:
            keys, md = set(fh.keys()), fh.metadata()
        assert {f"model.{k}" for k in m.state_dict()} <= keys
        assert any(k.startswith("optim.") for k in keys) and "rng.0.torch" in keys
        assert json.loads(md["state"])["epoch"] == 1

    def test_exceptions(self, tmp_path):
        with pytest.raises(ValueError, match="step"):
            save_checkpoint(tmp_path, -1, {}, {}, {})
        with pytest.raises(ValueError, match="no such file"):
            load_checkpoint(tmp_path / "nope.safetensors")
        bad = tmp_path / "step_000000001.safetensors"
        bad.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{garbage")
        with pytest.raises(ValueError, match="not a readable"):
            load_checkpoint(bad)
        from safetensors.torch import save_file

        save_file({"x": torch.zeros(1)}, str(tmp_path / "foreign.safetensors"))
        with pytest.raises(ValueError, match="not a posematcher training checkpoint"):
            load_checkpoint(tmp_path / "foreign.safetensors")


class TestAtomicity:
    def test_crash_while_writing_keeps_the_good_checkpoint(self, tmp_path, monkeypatch):
        m, opt = _trained()
        good = save_checkpoint(tmp_path, 5, m.state_dict(), opt.state_dict(), {"tag": "good"})
        good_bytes = good.read_bytes()
        import safetensors.torch as st

        real = st.save_file

        def torn_save(tensors, filename, metadata=None):  # a writer killed half-way through the file
            real(tensors, filename, metadata=metadata)
            with open(filename, "r+b") as fh:
                fh.truncate(os.path.getsize(filename) // 2)
            raise OSError("disk full")

        monkeypatch.setattr(st, "save_file", torn_save)
        with torch.no_grad():
            m[0].weight.add_(1.0)
        for step in (5, 6):  # neither the same name nor a newer one may appear
            with pytest.raises(OSError, match="disk full"):
                save_checkpoint(tmp_path, step, m.state_dict(), opt.state_dict(), {"tag": "bad"})
        assert good.read_bytes() == good_bytes
        assert [p.name for p in tmp_path.iterdir()] == [good.name]  # the partial temp file is gone
        assert latest_checkpoint(tmp_path) == good
        assert load_checkpoint(good).state["tag"] == "good"

    def test_stray_temp_file_of_a_killed_writer(self, tmp_path):
        m, opt = _trained()
        good = save_checkpoint(tmp_path, 5, m.state_dict(), opt.state_dict(), {})
        stray = tmp_path / f".step_000000009.safetensors.tmp-999999-deadbeef"
        stray.write_bytes(good.read_bytes()[:100])  # SIGKILL mid-write leaves this behind
        assert latest_checkpoint(tmp_path) == good
        assert list_checkpoints(tmp_path) == [(5, good)]
        save_checkpoint(tmp_path, 6, m.state_dict(), opt.state_dict(), {})
        assert not stray.exists()

    def test_unreadable_newest_is_skipped(self, tmp_path):
        m, opt = _trained()
        good = save_checkpoint(tmp_path, 5, m.state_dict(), opt.state_dict(), {})
        (tmp_path / "step_000000007.safetensors").write_bytes(b"not a checkpoint")
        assert latest_checkpoint(tmp_path) == good


class TestRetention:
    @pytest.mark.parametrize("keep", [1, 3])
    def test_keeps_the_last_n(self, tmp_path, keep):
        m, opt = _trained()
        for step in range(1, 7):
            save_checkpoint(tmp_path, step * 10, m.state_dict(), opt.state_dict(), {}, keep_last=keep)
        steps = [s for s, _ in list_checkpoints(tmp_path)]
        assert steps == [10 * s for s in range(7 - keep, 7)]
        assert latest_checkpoint(tmp_path).name == "step_000000060.safetensors"

    def test_zero_keeps_all(self, tmp_path):
        m, opt = _trained()
        for step in range(1, 5):
            save_checkpoint(tmp_path, step, m.state_dict(), opt.state_dict(), {}, keep_last=0)
        assert len(list_checkpoints(tmp_path)) == 4
