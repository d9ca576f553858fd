"""Validation of a torch model on held-out meshes: median ADD and ADD < 0.1 d recall of the
initial and refined poses, with initial poses drawn like the paper's training jitter."""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import default_collate

from .dataset import SyntheticPoseDataset
from .model.geometry import transform
from .sample import SampleConfig

_VAL_CACHE: dict = {}
VAL_SEED = 987_654


def validation_batches(val_zoo, scfg: SampleConfig, n: int, batch: int = 16) -> list[dict]:
    """A fixed, cached list of validation batches (same samples at every validation)."""
    key = (tuple(e.name for e in val_zoo), n, scfg)
    if key not in _VAL_CACHE:
        ds = SyntheticPoseDataset(val_zoo, scfg, seed=VAL_SEED, curriculum=None)
        items = [ds[i] for i in range(n)]
        _VAL_CACHE[key] = [default_collate(items[i : i + batch]) for i in range(0, n, batch)]
    return _VAL_CACHE[key]


def add_error(P: torch.Tensor, P_gt: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """(B, 4, 4), (B, 4, 4), (B, N, 3) -> (B,) mean point distance (metres)."""
    return (transform(P, pts) - transform(P_gt, pts)).norm(dim=-1).mean(-1)


@torch.no_grad()
def validate(model, val_zoo, scfg: SampleConfig, n: int = 64, iters: int = 4, device="cpu") -> dict:
    was_training = model.training
    model.eval()
    init, ref, diam = [], [], []
    for b in validation_batches(val_zoo, scfg, n):
        b = {k: v.to(device) for k, v in b.items()}
        P = model(b, iters=iters)["poses"][-1]
        init.append(add_error(b["T0"], b["T_gt"], b["model_points"]).cpu())
        ref.append(add_error(P, b["T_gt"], b["model_points"]).cpu())
        diam.append(b["diameter"].cpu())
    model.train(was_training)
    init, ref, diam = (torch.cat(x).numpy().astype(np.float64) for x in (init, ref, diam))
    return {
        "add_init_mm": float(np.median(init) * 1000), "add_mm": float(np.median(ref) * 1000),
        "recall_init": float(np.mean(init < 0.1 * diam)), "recall": float(np.mean(ref < 0.1 * diam)),
        "improved": float(np.mean(ref < init)),
    }


def main(argv=None) -> None:
    """Validate checkpoints on the same held-out samples (more of them than training's periodic
    validation uses, to tell close checkpoints apart):

        python -m scflow2_training.evaluate CKPT [CKPT ...] [--n 512] [--iters 4] [--pose-update MODE]

    --pose-update evaluates the weights with another pose-update mode (e.g. a
    gn_plus_correction model as gauss_newton: the regressor's correction switched off).
    """
    import argparse
    from dataclasses import replace
    from pathlib import Path

    from .model import ModelConfig, SCFlow2Lite
    from .train import build_zoo

    p = argparse.ArgumentParser(prog="python -m scflow2_training.evaluate", description=main.__doc__.split("\n")[0])
    p.add_argument("checkpoints", nargs="+", type=Path)
    p.add_argument("--n", type=int, default=512, help="validation samples")
    p.add_argument("--iters", type=int, default=None, help="iterations (default: the model's test_iters)")
    p.add_argument("--pose-update", default=None, help="override the checkpoint's pose-update mode")
    p.add_argument("--zoo", type=int, default=2000)
    p.add_argument("--registry-cache", type=Path, default=Path("cache/meshes"))
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    _, val_zoo = build_zoo(args.zoo, 0, args.registry_cache)
    for path in args.checkpoints:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
        cfg = ModelConfig.from_dict({**ckpt["config"], **({"pose_update": args.pose_update} if args.pose_update else {})})
        model = SCFlow2Lite(cfg)
        model.load_state_dict(ckpt["model"])
        scfg = replace(SampleConfig(), crop_size=cfg.crop_size, stride=cfg.stride)
        v = validate(model, val_zoo, scfg, n=args.n, iters=args.iters or cfg.test_iters)
        print(f"{path} (step {ckpt.get('step')}, {cfg.pose_update.value}): median ADD {v['add_init_mm']:.2f} -> {v['add_mm']:.2f} mm, "
              f"ADD<0.1d {100 * v['recall_init']:.1f} -> {100 * v['recall']:.1f} %, improved {100 * v['improved']:.1f} %")


if __name__ == "__main__":
    main()
