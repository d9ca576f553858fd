"""Equal-compute comparison of how an iteration's pose update is formed.

Each variant trains from scratch with the same seed, data stream, schedule and number of steps
(so the same samples and, up to the mode's own cost, the same compute), then the validation
history (novel meshes, paper jitter, `training/loop/evaluate.py`) is tabulated and plotted.

    python benchmarks/pose_update_modes.py --steps 1200 --val-every 300 --out benchmarks/pose_update_modes

Variants (`--variants`, default the three modes): regressor (the paper: the pose regressor
alone sets the update), gauss_newton (the dense SE(3) layer's rigid update only),
gn_plus_correction (Gauss-Newton base + regressor correction: the default until gauss_newton replaced it);
also no_shape_constraint and no_scene_flow (the paper's ablations, on gn_plus_correction).
Runs live in runs/modes/<variant> and resume if stopped.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

VARIANTS = {
    "regressor": ["--pose-update", "regressor"],
    "gauss_newton": ["--pose-update", "gauss_newton"],
    "gn_plus_correction": ["--pose-update", "gn_plus_correction"],
    "no_shape_constraint": ["--pose-update", "gn_plus_correction", "--no-shape-constraint"],
    "no_scene_flow": ["--pose-update", "gn_plus_correction", "--no-scene-flow"],
}


def read_history(run: Path) -> tuple[list[dict], list[dict]]:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    return [r for r in rows if r["kind"] == "train"], [r for r in rows if r["kind"] == "val"]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=1200)
    p.add_argument("--val-every", type=int, default=300)
    p.add_argument("--warmup", type=int, default=200)
    p.add_argument("--variants", nargs="+", default=["regressor", "gauss_newton", "gn_plus_correction"],
                   choices=list(VARIANTS))
    p.add_argument("--runs", type=Path, default=Path("runs/modes"))
    p.add_argument("--out", type=Path, default=Path("benchmarks/pose_update_modes"))
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    wall = {}
    for name in args.variants:
        run = args.runs / name
        t0 = time.time()
        subprocess.run([sys.executable, "-m", "scflow2_training.train", "--run", str(run), "--steps", str(args.steps),
                        "--val-every", str(args.val_every), "--warmup", str(args.warmup), "--threads", "1",
                        "--seed", "0", *VARIANTS[name]], check=True)
        wall[name] = time.time() - t0
    summary = {}
    for name in args.variants:
        train, val = read_history(args.runs / name)
        span = train[-1]["time"] - train[0]["time"] if len(train) > 1 else float("nan")
        steps = train[-1]["step"] - train[0]["step"] if len(train) > 1 else 0
        summary[name] = {"val": val, "s_per_step": span / max(steps, 1),
                         "final_pose_loss": sum(r["pose"] for r in train[-5:]) / max(len(train[-5:]), 1),
                         "first_pose_loss": sum(r["pose"] for r in train[:5]) / max(len(train[:5]), 1)}
    (args.out / "pose_update_modes.json").write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()},
                                                                  "wall_s_this_call": wall, "summary": summary}, indent=1))
    steps = sorted({v["step"] for s in summary.values() for v in s["val"]})
    init = next(iter(summary.values()))["val"][0]["add_init_mm"] if steps else float("nan")
    lines = ["# Pose-update modes at equal compute", "",
             f"Command: `python benchmarks/pose_update_modes.py --steps {args.steps} --val-every {args.val_every} "
             f"--variants {' '.join(args.variants)}`  ",
             f"Each variant: trained from scratch, seed 0, batch 8, the same sample stream and schedule (warm-up "
             f"{args.warmup}, cosine to {args.steps}), 4 training iterations; validation = 64 novel-mesh samples "
             f"(held-out handle family and split), paper jitter, initial median ADD {init:.1f} mm, evaluated at 4 "
             "iterations. CPU only.", "",
             "| variant | s/step | pose loss first -> last | " + " | ".join(f"ADD @{s} (mm)" for s in steps)
             + " | ADD<0.1d @last | improved @last |", "|" + "---|" * (len(steps) + 5)]
    for name, s in summary.items():
        by = {v["step"]: v for v in s["val"]}
        last = s["val"][-1] if s["val"] else {}
        lines.append(f"| {name} | {s['s_per_step']:.2f} | {s['first_pose_loss']:.4f} -> {s['final_pose_loss']:.4f} | "
                     + " | ".join(f"{by[t]['add_mm']:.1f}" if t in by else "-" for t in steps)
                     + f" | {100 * last.get('recall', float('nan')):.1f} % | {100 * last.get('improved', float('nan')):.1f} % |")
    (args.out / "pose_update_modes.md").write_text("\n".join(lines) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for name, s in summary.items():
        train, _ = read_history(args.runs / name)
        ax[0].plot([r["step"] for r in train], [r["pose"] for r in train], lw=0.8, label=name)
        ax[1].plot([v["step"] for v in s["val"]], [v["add_mm"] for v in s["val"]], "-o", ms=3, label=name)
    ax[1].axhline(init, color="k", ls="--", lw=0.8, label="initial")
    ax[0].set_title("training pose loss"), ax[0].set_xlabel("step"), ax[0].set_yscale("log"), ax[0].legend()
    ax[1].set_title("validation median ADD (novel meshes)"), ax[1].set_xlabel("step"), ax[1].set_ylabel("mm"), ax[1].legend()
    fig.tight_layout()
    fig.savefig(args.out / "pose_update_modes.png", dpi=90)
    print((args.out / "pose_update_modes.md").read_text())


if __name__ == "__main__":
    main()
