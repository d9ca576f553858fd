"""The training command (training/loop/train.py) end to end on a tiny zoo: checkpoints, validation
files, exact resume, and changing the iteration count of a trained model.

All steps stay inside the warm-up (--warmup 4), where the learning rate does not depend on
--steps, so a run stopped at step 2 and resumed to step 4 must equal one run to step 4.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from scflow2_training.loop.train import WORKER_CRASH_SKIP, main  # noqa: E402


def _args(run: Path, steps: int, *extra: str) -> list[str]:
    return ["--run", str(run), "--steps", str(steps), "--warmup", "4", "--batch", "2", "--workers", "0",
            "--zoo", "12", "--registry-cache", str(run / "no-registry"), "--val-every", "2", "--val-samples", "2",
            "--threads", "1", *extra]


def _weights(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=False)


def test_resume_is_exact_and_iterations_can_change(tmp_path):
    straight, split = tmp_path / "straight", tmp_path / "split"
    main(_args(straight, 4))
    main(_args(split, 2))
    assert _weights(split / "last.pt")["step"] == 2
    main(_args(split, 4))  # resumes from split/last.pt

    a, b = _weights(straight / "last.pt"), _weights(split / "last.pt")
    assert a["step"] == b["step"] == 4
    with pytest.raises(SystemExit, match="at step 4, at or past --steps 4 .*nothing to train; give a larger --steps"):
        main(_args(straight, 4))  # a finished schedule (a burst given no --steps would otherwise train nothing)
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), f"{k} differs after resume"
    assert a["opt"]["state"].keys() == b["opt"]["state"].keys()
    # the files a run leaves: metrics log with training and validation rows, curves, best / per-validation weights
    rows = [json.loads(line) for line in (split / "metrics.jsonl").read_text().splitlines()]
    vals = [r for r in rows if r["kind"] == "val"]
    assert [r["step"] for r in vals] == [2, 4] and all(r["add_mm"] > 0 for r in vals)
    assert (split / "curves.png").stat().st_size > 0 and (split / "best.pt").exists()
    assert (split / "weights_000002.pt").exists() and (split / "weights_000004.pt").exists()
    assert a["config"]["train_iters"] == 4

    # --iters given on a resumed run replaces the checkpoint's count (weights are not touched by it)
    main(_args(split, 5, "--iters", "2"))
    c = _weights(split / "last.pt")
    assert c["step"] == 5 and c["config"]["train_iters"] == c["config"]["test_iters"] == 2
    # and --init starts a new run from a checkpoint
    main(_args(tmp_path / "from_init", 5, "--init", str(straight / "last.pt")))
    d = _weights(tmp_path / "from_init" / "last.pt")
    assert d["step"] == 5 and d["config"]["train_iters"] == 4


def test_rho_max_widens_the_training_crops_only(tmp_path, capsys):
    from scflow2_training.model import ModelConfig
    from scflow2_training.loop.train import parse_args, sample_configs

    assert parse_args(["--run", "r"]).rho_max == 1.25  # SampleConfig's default range
    train_cfg, val_cfg = sample_configs(ModelConfig(), parse_args(["--run", "r", "--rho-max", "1.6"]))
    assert train_cfg.rho_range == (1.0, 1.6) and val_cfg.rho_range == (1.0, 1.25)
    assert train_cfg.crop_size == val_cfg.crop_size == ModelConfig().crop_size
    for bad in ("1.0", "0.5", "9"):
        with pytest.raises(SystemExit):
            parse_args(["--run", "r", "--rho-max", bad])
        assert "--rho-max must be in" in capsys.readouterr().err
    main(_args(tmp_path / "wide", 2, "--rho-max", "1.8"))
    ck = _weights(tmp_path / "wide" / "last.pt")
    assert ck["step"] == 2 and ck["args"]["rho_max"] == "1.8"


def test_a_failing_data_loader_is_restarted_past_the_bad_samples(tmp_path, monkeypatch, capsys):
    from scflow2_training.data.dataset import SyntheticPoseDataset

    real, failed = SyntheticPoseDataset.__getitem__, []

    def flaky(self, i):
        if self.start + i == 2 and not failed:  # the first sample of the second batch, once
            failed.append(i)
            raise RuntimeError("worker died")
        return real(self, i)

    monkeypatch.setattr(SyntheticPoseDataset, "__getitem__", flaky)
    main(_args(tmp_path / "flaky", 3))
    assert failed and "data loader failed at step 1" in capsys.readouterr().out  # (tqdm.write: stdout)
    ck = _weights(tmp_path / "flaky" / "last.pt")
    assert ck["step"] == 3 and ck["skipped"] == WORKER_CRASH_SKIP * 2  # (batch 2) a resume goes on past them too


def test_a_data_loader_that_keeps_failing_stops_the_run_with_its_checkpoint(tmp_path, monkeypatch):
    """A loader that fails on every restart (a broken setup, or workers killed with the trainer)
    ends the run after LOADER_RESTARTS restarts instead of restarting for ever; last.pt is kept."""
    from scflow2_training.data.dataset import SyntheticPoseDataset
    from scflow2_training.loop.train import LOADER_RESTARTS

    real, calls = SyntheticPoseDataset.__getitem__, []

    def broken(self, i):
        if self.start + i >= 2:  # every sample from the second batch on
            calls.append(i)
            raise RuntimeError("worker died")
        return real(self, i)

    monkeypatch.setattr(SyntheticPoseDataset, "__getitem__", broken)
    with pytest.raises(RuntimeError, match=f"data loader failed at step 1 \\({LOADER_RESTARTS + 1} times in a row\\)"):
        main(_args(tmp_path / "broken", 3))
    assert len(calls) == LOADER_RESTARTS + 1
    assert _weights(tmp_path / "broken" / "last.pt")["step"] == 1


def test_a_deadline_in_the_past_stops_before_the_first_step(tmp_path):
    main(_args(tmp_path / "late", 3, "--deadline", "1"))
    assert _weights(tmp_path / "late" / "last.pt")["step"] == 0


def _torchrun(run: Path, steps: int, *extra: str, timeout: float = 240.0):
    """The training command under torchrun: two CPU ranks (gloo), as README's DDP line."""
    import os
    import subprocess
    import sys

    args = ["--run-dir", *_args(run, steps, *extra)[1:]]  # (torchrun's parser rejects --run: its --run-path)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           "-m", "scflow2_training.train", *args], env=env, capture_output=True, text=True, timeout=timeout)


def test_ddp_on_two_cpu_ranks_trains_resumes_and_stops_together(tmp_path):
    """DDP on the CPU (gloo): the default (Gauss-Newton) model leaves its pose head unused, which
    stopped plain DDP at the second step; a time-boxed run must stop every rank at the same step
    (a rank that went on would wait in the gradient all-reduce for ever: the timeout catches it)."""
    run = tmp_path / "ddp"
    r = _torchrun(run, 4)
    assert r.returncode == 0, r.stderr[-3000:]
    ck = _weights(run / "last.pt")
    assert ck["step"] == 4
    assert [h["step"] for h in ck["history"] if h["kind"] == "val"] == [2, 4]
    assert all(torch.isfinite(v).all() for v in ck["model"].values())
    r = _torchrun(run, 100_000, "--minutes", "0.1")  # resumes at 4, stops on the clock
    assert r.returncode == 0, r.stderr[-3000:]
    assert 4 < _weights(run / "last.pt")["step"] < 100_000
    assert "resumed at step 4" in r.stdout
