"""Validation of a torch model on held-out meshes: median ADD and ADD < 0.1 d recall of the
initial and refined poses, with initial poses drawn like the paper's training jitter."""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import default_collate

from ..data.dataset import SyntheticPoseDataset
from ..data.sample import SampleConfig
from ..model.geometry import transform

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


def adds_error(P: torch.Tensor, P_gt: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """(B, 4, 4), (B, 4, 4), (B, N, 3) -> (B,) ADD-S: mean distance from each estimated point to
    the nearest ground-truth point (metres)."""
    return torch.cdist(transform(P, pts), transform(P_gt, pts)).min(-1).values.mean(-1)


def sample_meshes(val_zoo, n: int) -> list:
    """The zoo entry of each of the first n validation samples (SyntheticPoseDataset's first draw
    from default_rng([VAL_SEED, i]))."""
    return [val_zoo[int(np.random.default_rng([VAL_SEED, i]).integers(len(val_zoo)))] for i in range(n)]


@torch.no_grad()
def validate(model, val_zoo, scfg: SampleConfig, n: int = 64, iters: int = 4, device="cpu",
             symmetric: np.ndarray | None = None, size_edges_m: tuple[float, ...] | None = None) -> dict:
    """symmetric: (n,) bool, whether each sample's mesh is symmetric (bench/symmetry.py); given,
    the result also has "recall_s" / "recall_s_init": ADD(-S) < 0.1 d (ADD-S for the symmetric).
    size_edges_m: diameter bin edges (metres, increasing); given, the result also has "by_size":
    one dict per bin (below the first edge, between edges, above the last) with its "range_mm",
    "n", "add_mm" (median), "recall" (and "recall_s" with symmetric)."""
    was_training = model.training
    model.eval()
    init, ref, diam, init_s, ref_s = [], [], [], [], []
    for b in validation_batches(val_zoo, scfg, n):
        b = {k: v.to(device) for k, v in b.items()}
        P = model(b, iters=iters)["poses"][-1]
        init.append(add_error(b["T0"], b["T_gt"], b["model_points"]).cpu())
        ref.append(add_error(P, b["T_gt"], b["model_points"]).cpu())
        diam.append(b["diameter"].cpu())
        if symmetric is not None:
            init_s.append(adds_error(b["T0"], b["T_gt"], b["model_points"]).cpu())
            ref_s.append(adds_error(P, b["T_gt"], b["model_points"]).cpu())
    model.train(was_training)
    init, ref, diam = (torch.cat(x).numpy().astype(np.float64) for x in (init, ref, diam))
    out = {
        "add_init_mm": float(np.median(init) * 1000), "add_mm": float(np.median(ref) * 1000),
        "recall_init": float(np.mean(init < 0.1 * diam)), "recall": float(np.mean(ref < 0.1 * diam)),
        "improved": float(np.mean(ref < init)),
    }
    if symmetric is not None:
        sym = np.asarray(symmetric, bool)
        e0 = np.where(sym, torch.cat(init_s).numpy(), init)
        e1 = np.where(sym, torch.cat(ref_s).numpy(), ref)
        out.update(recall_s_init=float(np.mean(e0 < 0.1 * diam)), recall_s=float(np.mean(e1 < 0.1 * diam)),
                   n_symmetric=int(sym.sum()), recall_nonsym=float(np.mean((ref < 0.1 * diam)[~sym])) if (~sym).any() else None)
    if size_edges_m is not None:
        edges = [0.0, *size_edges_m, np.inf]
        out["by_size"] = []
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = (diam >= lo) & (diam < hi)
            row = {"range_mm": (lo * 1000, hi * 1000), "n": int(sel.sum()),
                   "add_mm": float(np.median(ref[sel]) * 1000) if sel.any() else None,
                   "recall": float(np.mean(ref[sel] < 0.1 * diam[sel])) if sel.any() else None}
            if symmetric is not None:
                row["recall_s"] = float(np.mean(e1[sel] < 0.1 * diam[sel])) if sel.any() else None
            out["by_size"].append(row)
    return out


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

    from ..data.zoo import build_zoo
    from ..model import ModelConfig, SCFlow2Lite

    p = argparse.ArgumentParser(prog="python -m scflow2_training.evaluate", description=main.__doc__.split("\n")[0])
    p.add_argument("checkpoints", nargs="+", type=Path)
    p.add_argument("--n", type=int, default=512, help="validation samples")
    p.add_argument("--iters", type=int, default=None, help="iterations (default: the model's test_iters)")
    p.add_argument("--pose-update", default=None, help="override the checkpoint's pose-update mode")
    p.add_argument("--zoo", type=int, default=2000)
    p.add_argument("--registry-cache", type=Path, default=Path("cache/meshes"))
    p.add_argument("--symmetric", action="store_true",
                   help="also ADD(-S) < 0.1 d: ADD-S for the samples whose mesh has a symmetry (bench/symmetry.py; "
                        "~1-3 s per new mesh, kept in cache/symmetries)")
    p.add_argument("--by-size", nargs="*", type=float, default=None, metavar="MM",
                   help="also per object size: diameter bin edges in mm (default with no value: 80 150 250)")
    args = p.parse_args(argv)
    edges = None if args.by_size is None else tuple(x / 1000 for x in (args.by_size or (80.0, 150.0, 250.0)))
    if edges is not None and (any(e <= 0 for e in edges) or list(edges) != sorted(set(edges))):
        p.error(f"--by-size edges must be positive and increasing (mm), got {args.by_size}")
    torch.set_num_threads(1)
    _, val_zoo = build_zoo(args.zoo, 0, args.registry_cache)
    symmetric = _symmetric_samples(val_zoo, args.n) if args.symmetric else None
    for path in args.checkpoints:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
        cfg = ModelConfig.from_dict({**ckpt["config"], **({"pose_update": args.pose_update} if args.pose_update else {})})
        model = SCFlow2Lite(cfg)
        model.load_state_dict(ckpt["model"])
        scfg = replace(SampleConfig(), crop_size=cfg.crop_size, stride=cfg.stride)
        v = validate(model, val_zoo, scfg, n=args.n, iters=args.iters or cfg.test_iters, symmetric=symmetric,
                     size_edges_m=edges)
        print(f"{path} (step {ckpt.get('step')}, {cfg.pose_update.value}): median ADD {v['add_init_mm']:.2f} -> {v['add_mm']:.2f} mm, "
              f"ADD<0.1d {100 * v['recall_init']:.1f} -> {100 * v['recall']:.1f} %, improved {100 * v['improved']:.1f} %"
              + (f"; ADD(-S)<0.1d {100 * v['recall_s_init']:.1f} -> {100 * v['recall_s']:.1f} % ({v['n_symmetric']} of "
                 f"{args.n} samples symmetric; ADD<0.1d on the others {_pct(v['recall_nonsym'])})" if symmetric is not None else ""))
        for row in v.get("by_size", []):
            lo, hi = row["range_mm"]
            add = "-" if row["add_mm"] is None else f"{row['add_mm']:.2f} mm"
            print(f"  diameter {lo:.0f}-{hi:.0f} mm: n {row['n']}, median ADD {add}, ADD<0.1d {_pct(row['recall'])}"
                  + (f", ADD(-S)<0.1d {_pct(row['recall_s'])}" if "recall_s" in row else ""))


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def _symmetric_samples(val_zoo, n: int) -> np.ndarray:
    """(n,) bool: does each validation sample's mesh have a symmetry (bench/symmetry.py)?"""
    from tqdm import tqdm

    from ..bench.frames import zoo_entry_source

    entries = sample_meshes(val_zoo, n)
    unique = {e.name: e for e in entries}
    flags = {name: len(zoo_entry_source(e, 0).symmetries) > 1 for name, e in tqdm(unique.items(), desc="symmetries")}
    return np.array([flags[e.name] for e in entries])


if __name__ == "__main__":
    main()
