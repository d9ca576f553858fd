"""Train SCFlow2-Lite: one command starts or resumes a run.

    python -m scflow2_training.train --run runs/default [--minutes 20] [--steps 30000]

Checkpoints (`last.pt` every --ckpt-minutes and on exit, `best.pt` by validation median ADD,
`weights_<step>.pt` (model only) at every validation)
hold the model, optimiser, schedule step and the data position, so a resumed run continues
the same sample stream. Metrics go to `metrics.jsonl`, curves to `curves.png`. CUDA is used
when present; under torchrun each rank draws its own sample stream (DDP).
`--minutes N` is the time-boxed mode for short GPU bursts: train N minutes from the latest
checkpoint in --run (or --init), then write the checkpoint and stop (`--deadline T`: stop at
the wall-clock time T instead, as training/offline/run.sh does). A run already at --steps
stops with an error (nothing to train).
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import signal
import time
from dataclasses import replace
from pathlib import Path

import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from ..data.dataset import Curriculum, SyntheticPoseDataset
from ..data.sample import SampleConfig
from ..data.zoo import build_zoo
from ..model import ModelConfig, PoseUpdateMode, SCFlow2Lite
from ..model.config import DepthResidual
from .evaluate import validate
from .loss import sequence_loss

WORKER_CRASH_SKIP = 16  # batches skipped when a worker dies (the prefetch window holds the bad sample)
LOADER_RESTARTS = 3  # consecutive data-loader failures before the run stops (a broken setup, not a bad sample)
DDP_TIMEOUT_MIN = 30  # collectives wait this long (the other ranks wait while rank 0 validates and saves)


def _worker_init(_worker_id: int) -> None:
    """One thread per worker for OpenCV and torch (the workers share the CPU cores with the trainer)."""
    import cv2

    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def make_loader(ds: SyntheticPoseDataset, args, start: int) -> DataLoader:
    """A DataLoader over ds from sample index `start` (forkserver workers: no fork after the
    trainer's threads exist)."""
    ds.start = start
    kw = {"multiprocessing_context": "forkserver", "persistent_workers": True, "prefetch_factor": 4,
          "worker_init_fn": _worker_init} if args.workers else {}
    return DataLoader(ds, batch_size=args.batch, num_workers=args.workers, pin_memory=torch.cuda.is_available(), **kw)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", "--run-dir", dest="run", type=Path, required=True,
                   help="run folder (created or resumed); under torchrun write --run-dir (torchrun's own parser "
                        "rejects --run as an ambiguous abbreviation of its --run-path)")
    p.add_argument("--init", type=Path, help="start from this checkpoint when --run has none")
    p.add_argument("--steps", type=int, default=30_000, help="total steps of the schedule")
    p.add_argument("--minutes", type=float, default=None, help="stop after this many minutes of training")
    p.add_argument("--deadline", type=float, default=None,
                   help="stop at this wall-clock time (seconds since the epoch; burst_run.sh's budget)")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--warmup", type=int, default=500)
    p.add_argument("--iters", type=int, default=None,
                   help="refinement iterations in training and the test default (ModelConfig's 4 for a new run; "
                        "given with --init or a resumed run, it replaces the checkpoint's count)")
    p.add_argument("--pose-update", choices=[m.value for m in PoseUpdateMode], default=PoseUpdateMode.GAUSS_NEWTON.value)
    p.add_argument("--no-shape-constraint", action="store_true")
    p.add_argument("--no-scene-flow", action="store_true")
    p.add_argument("--official-depth-residual", action="store_true")
    p.add_argument("--zoo", type=int, default=2000, help="procedural meshes")
    p.add_argument("--registry-cache", type=Path, default=Path("cache/meshes"))
    p.add_argument("--curriculum-start", type=float, default=0.35)
    p.add_argument("--curriculum-samples", type=int, default=60_000)
    p.add_argument("--size-bias", type=float, default=0.0,
                   help="draw objects with probability ~ diameter^-bias (0: uniform; 1: twice as many under 80 mm)")
    p.add_argument("--rho-max", type=float, default=SampleConfig.rho_range[1],
                   help="training crops are rho x the object's projected extent, rho ~ U(1.0, RHO_MAX) "
                        "(validation keeps the default range, so its figures stay comparable)")
    p.add_argument("--val-every", type=int, default=500)
    p.add_argument("--val-samples", type=int, default=64)
    p.add_argument("--ckpt-minutes", type=float, default=5.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    args = p.parse_args(argv)
    if not SampleConfig.rho_range[0] < args.rho_max <= 4.0:
        p.error(f"--rho-max must be in ({SampleConfig.rho_range[0]}, 4] (crop side / object extent), got {args.rho_max}")
    return args


def _iteration_counts(args) -> dict:
    """--iters as ModelConfig fields ({} when not given: the config's own / the checkpoint's)."""
    return {"train_iters": args.iters, "test_iters": args.iters} if args.iters else {}


def model_config(args) -> ModelConfig:
    return ModelConfig(
        pose_update=PoseUpdateMode(args.pose_update), shape_constraint=not args.no_shape_constraint,
        scene_flow=not args.no_scene_flow, **_iteration_counts(args),
        depth_residual=DepthResidual.OFFICIAL_INVERSE if args.official_depth_residual else DepthResidual.METRIC,
    )


def sample_configs(cfg: ModelConfig, args) -> tuple[SampleConfig, SampleConfig]:
    """-> (training, validation) sample configs: the model's crop; --rho-max widens the training
    crops only, so that validation figures stay comparable across runs."""
    val_cfg = replace(SampleConfig(), crop_size=cfg.crop_size, stride=cfg.stride)
    return replace(val_cfg, rho_range=(val_cfg.rho_range[0], args.rho_max)), val_cfg


def lr_at(step: int, args) -> float:
    """Linear warm-up, then cosine to 5 % of the peak."""
    if step < args.warmup:
        return args.lr * (step + 1) / args.warmup
    q = min(1.0, (step - args.warmup) / max(args.steps - args.warmup, 1))
    return args.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * q)))


def save(path: Path, model, opt, step: int, cfg: ModelConfig, args, history: list, best: float, skipped: int) -> None:
    """skipped: samples passed over after data-loader failures (the stream resumes at
    step * batch + skipped)."""
    tmp = path.with_suffix(".tmp")
    torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "step": step, "skipped": skipped, "config": cfg.to_dict(),
                "args": {k: str(v) for k, v in vars(args).items()}, "history": history, "best": best}, tmp)
    os.replace(tmp, path)


def plot_curves(history: list, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    train = [h for h in history if h["kind"] == "train"]
    val = [h for h in history if h["kind"] == "val"]
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    if train:
        ax[0].plot([h["step"] for h in train], [h["loss"] for h in train], lw=0.8, label="loss")
        ax[0].plot([h["step"] for h in train], [10 * h["pose"] for h in train], lw=0.8, label="10 x pose")
        ax[0].set_yscale("log"), ax[0].set_xlabel("step"), ax[0].legend(), ax[0].set_title("training")
    if val:
        s = [h["step"] for h in val]
        ax[1].plot(s, [h["add_init_mm"] for h in val], "k--", label="initial median ADD")
        ax[1].plot(s, [h["add_mm"] for h in val], "b-o", ms=3, label="refined median ADD")
        ax[1].set_xlabel("step"), ax[1].set_ylabel("mm"), ax[1].legend(), ax[1].set_title("validation (novel meshes)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _should_stop(local: bool, world: int, device: torch.device) -> bool:
    """One stop decision for all DDP ranks: True when any rank wants to stop (--minutes ran out,
    SIGTERM). Ranks decide alone otherwise, and one that stops while another goes on to its next
    step leaves that one waiting in DDP's gradient all-reduce for ever."""
    if world == 1:
        return local
    flag = torch.tensor([1.0 if local else 0.0], device=device)  # (NCCL reduces CUDA tensors only)
    torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
    return bool(flag.item())


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    rank = int(os.environ.get("RANK", 0))
    world = int(os.environ.get("WORLD_SIZE", 1))
    device = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if torch.cuda.is_available() else "cpu")
    if device.type == "cuda":
        torch.cuda.set_device(device)
        torch.backends.cudnn.benchmark = True  # (fixed crop size: the fastest convolution algorithms, found once)
    if world > 1:
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo",
                                             timeout=datetime.timedelta(minutes=DDP_TIMEOUT_MIN))
    args.run.mkdir(parents=True, exist_ok=True)
    last = args.run / "last.pt"
    source = last if last.exists() else args.init  # (None: a new run)
    ckpt = torch.load(source, map_location="cpu", weights_only=False) if source else None
    # iterations are not parameters: a trained model can go on with another count (--iters)
    cfg = replace(ModelConfig.from_dict(ckpt["config"]), **_iteration_counts(args)) if ckpt else model_config(args)
    torch.manual_seed(args.seed)
    model = SCFlow2Lite(cfg).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    step, history, best, skipped = 0, [], float("inf"), 0
    if ckpt:
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["opt"])
        step, history, best, skipped = ckpt["step"], ckpt["history"], ckpt.get("best", float("inf")), ckpt.get("skipped", 0)
        print(f"resumed at step {step} from {source}")
    if step >= args.steps:
        raise SystemExit(f"train: {source} is at step {step}, at or past --steps "
                         f"{args.steps} (the schedule's total): nothing to train; give a larger --steps")
    # (find_unused_parameters: the Gauss-Newton mode computes the pose head but does not use it,
    # and the ablations leave other parts unused; DDP would stop at the second step otherwise)
    ddp = torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=True) if world > 1 else model
    train_zoo, val_zoo = build_zoo(args.zoo, args.seed, args.registry_cache)
    scfg, val_cfg = sample_configs(cfg, args)
    cur = Curriculum(args.curriculum_start, args.curriculum_samples)
    ds = SyntheticPoseDataset(train_zoo, scfg, seed=args.seed * 1000 + rank, curriculum=cur, size_bias=args.size_bias)
    loader = make_loader(ds, args, start=step * args.batch + skipped)  # (sets ds.start)
    print(f"meshes: {len(train_zoo)} train / {len(val_zoo)} val; params {sum(p.numel() for p in model.parameters()):,}; device {device}")
    stop = {"now": False}
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    t_start = t_ckpt = time.time()
    deadline = min(t_start + (args.minutes * 60 if args.minutes is not None else math.inf),
                   args.deadline if args.deadline is not None else math.inf)  # (--minutes, --deadline)
    bar = tqdm(total=args.steps, initial=step, disable=rank != 0, dynamic_ncols=True)
    it = iter(loader)
    try:
        while step < args.steps:
            if _should_stop(stop["now"] or time.time() > deadline, world, device):
                break
            batch, failures = None, 0
            while batch is None:  # (retried here, not by the outer loop: its stop check is a collective)
                try:
                    batch = next(it)
                except RuntimeError as exc:  # a data worker died: restart the loader past the bad samples
                    failures += 1
                    if stop["now"] or failures > LOADER_RESTARTS:  # (SIGTERM kills the workers too; or broken)
                        raise RuntimeError(f"data loader failed at step {step} ({failures} times in a row"
                                           f"{', after SIGTERM' if stop['now'] else ''}); last.pt keeps step {step}") from exc
                    skipped += WORKER_CRASH_SKIP * args.batch
                    tqdm.write(f"data loader failed at step {step} ({exc}); restarting it, skipping {WORKER_CRASH_SKIP} batches")
                    del it, loader
                    loader = make_loader(ds, args, start=step * args.batch + skipped)
                    it = iter(loader)
            batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
            for g in opt.param_groups:
                g["lr"] = lr_at(step, args)
            out = ddp(batch)
            loss, logs = sequence_loss(out, batch, cfg.stride)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            loss = loss.detach()
            gnorm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0))
            if not math.isfinite(gnorm):  # (the norm of the all-reduced gradients: the same decision on every rank)
                tqdm.write(f"non-finite gradient at step {step} (loss {float(loss):.4g}); skipping the update")
                opt.zero_grad(set_to_none=True)
                continue
            opt.step()
            step += 1
            bar.update(1)
            if step % 20 == 0 and rank == 0:
                history.append({"kind": "train", "step": step, "loss": float(loss), **logs, "gnorm": gnorm,
                                "lr": lr_at(step, args), "time": time.time()})
                bar.set_postfix(loss=f"{float(loss):.3f}", pose=f"{logs['pose']:.4f}")
                with open(args.run / "metrics.jsonl", "a") as f:
                    f.write(json.dumps(history[-1]) + "\n")
            if rank == 0 and step % args.val_every == 0:
                v = validate(model, val_zoo, val_cfg, n=args.val_samples, iters=cfg.test_iters, device=device)
                history.append({"kind": "val", "step": step, **v, "time": time.time()})
                with open(args.run / "metrics.jsonl", "a") as f:
                    f.write(json.dumps(history[-1]) + "\n")
                tqdm.write(f"step {step}: val median ADD {v['add_init_mm']:.1f} -> {v['add_mm']:.1f} mm, "
                           f"ADD<0.1d {v['recall_init']:.2f} -> {v['recall']:.2f}")
                torch.save({"model": model.state_dict(), "step": step, "config": cfg.to_dict(), "val": v},
                           args.run / f"weights_{step:06d}.pt")  # every validated state stays selectable
                if v["add_mm"] < best:
                    best = v["add_mm"]
                    save(args.run / "best.pt", model, opt, step, cfg, args, history, best, skipped)
                plot_curves(history, args.run / "curves.png")
            if rank == 0 and time.time() - t_ckpt > args.ckpt_minutes * 60:
                save(last, model, opt, step, cfg, args, history, best, skipped)
                t_ckpt = time.time()
    finally:
        if rank == 0:
            save(last, model, opt, step, cfg, args, history, best, skipped)
            plot_curves(history, args.run / "curves.png")
            print(f"saved {last} at step {step} ({(time.time() - t_start) / 60:.1f} min this run)")
        bar.close()
        if world > 1:
            torch.distributed.destroy_process_group()


if __name__ == "__main__":
    main()
