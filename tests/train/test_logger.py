from posematcher.train.logger import CSVLogger, TensorBoardLogger, read_csv


class TestCSVLogger:
    def test_columns_fixed_by_first_row(self, tmp_path):
        lg = CSVLogger(tmp_path / "log.csv")
        lg.log({"step": 1, "loss": 0.5, "ok": True})
        lg.log({"step": 2, "loss": float("nan"), "extra": 3})
        lg.close()
        rows = read_csv(tmp_path / "log.csv")
        assert rows == [{"step": "1", "loss": "0.5", "ok": "1"}, {"step": "2", "loss": "nan", "ok": ""}]

    def test_floats_round_trip_exactly(self, tmp_path):
        x = 0.1 + 0.2
        lg = CSVLogger(tmp_path / "log.csv")
        lg.log({"step": 1, "loss": x})
        lg.close()
        assert float(read_csv(tmp_path / "log.csv")[0]["loss"]) == x

    def test_resume_truncates_and_drops_a_torn_line(self, tmp_path):
        p = tmp_path / "log.csv"
        lg = CSVLogger(p)
        for s in range(1, 6):
            lg.log({"step": s, "loss": s / 10})
        lg.close()
        with open(p, "a") as fh:
            fh.write("6,0.")  # a writer killed mid-line
        assert [r["step"] for r in read_csv(p)] == ["1", "2", "3", "4", "5"]
        lg = CSVLogger(p, keep_until_step=3)
        lg.log({"step": 4, "loss": 9.0})
        lg.close()
        assert [(r["step"], r["loss"]) for r in read_csv(p)] == [("1", "0.1"), ("2", "0.2"), ("3", "0.3"), ("4", "9.0")]

    def test_fresh_run_overwrites(self, tmp_path):
        p = tmp_path / "log.csv"
        p.write_text("step,loss\n1,2\n")
        CSVLogger(p).close()
        assert read_csv(p) == []

    def test_tensorboard_optional(self, tmp_path):
        tb = TensorBoardLogger(tmp_path / "tb")
        tb.log("train", {"step": 1, "loss": 1.0}, 1)  # a no-op without tensorboard installed
        tb.close()
