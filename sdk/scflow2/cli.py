"""Command line: `scflow2 <command>`. Each command is a thin layer over the public API.

    scflow2 demo --out DIR                      bundled sample scene, overlay + JSON
    scflow2 refine --rgb --depth --K --mesh --pose --out DIR
    scflow2 refine-bop --dataset DIR --results IN.csv --out OUT.csv
    scflow2 bench render | refine
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from .errors import Scflow2Error


def _model(args):
    from . import PoseRefiner, RefinerConfig, default_model_dir

    config = RefinerConfig(relocate_below=0.0) if getattr(args, "no_relocate", False) else RefinerConfig()
    return PoseRefiner.from_onnx(args.model or default_model_dir(), threads=args.threads, config=config)


def _cmd_demo(args) -> int:
    from .demo import run_demo

    r = run_demo(Path(args.out), Path(args.model) if args.model else None)
    print(f"status {r['status']}: ADD {r['before']['add_mm']:.1f} -> {r['after']['add_mm']:.1f} mm, "
          f"rotation {r['before']['rot_deg']:.2f} -> {r['after']['rot_deg']:.2f} deg, "
          f"{r['timings_ms']['total']:.0f} ms; wrote {args.out}/overlay.png and result.json")
    return 0


def _read_matrix(text: str, shape: tuple[int, int], what: str) -> np.ndarray:
    """A JSON file or inline JSON / whitespace list of numbers -> array of `shape`."""
    raw = text
    if len(text) < 1024 and not text.lstrip().startswith("[") and Path(text).is_file():
        raw = Path(text).read_text()
    try:
        vals = np.asarray(json.loads(raw), dtype=np.float64)
    except (json.JSONDecodeError, ValueError):
        vals = np.asarray(raw.replace(",", " ").split(), dtype=np.float64)
    if vals.size != shape[0] * shape[1]:
        raise SystemExit(f"--{what}: expected {shape[0] * shape[1]} numbers, got {vals.size}")
    return vals.reshape(shape)


def _cmd_refine(args) -> int:
    import cv2

    from .overlay import AFTER_BGR, BEFORE_BGR, draw_overlay
    from .render import PreparedMesh

    bgr = cv2.imread(args.rgb, cv2.IMREAD_COLOR)
    raw = cv2.imread(args.depth, cv2.IMREAD_UNCHANGED)
    if bgr is None or raw is None:
        raise SystemExit(f"cannot read --rgb {args.rgb} or --depth {args.depth}")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    depth = raw.astype(np.float32) * args.depth_scale
    K = _read_matrix(args.K, (3, 3), "K")
    pose = _read_matrix(args.pose, (4, 4), "pose")
    if args.pose_units == "mm":
        pose[:3, 3] /= 1000.0
    mask = None
    if args.mask:
        mask = cv2.imread(args.mask, cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise SystemExit(f"cannot read --mask {args.mask}")
    mesh = PreparedMesh(args.mesh, units=args.mesh_units)
    res = _model(args).refine(rgb, depth, K, mesh, pose, iterations=args.iterations, mask=mask)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "result.json").write_text(json.dumps({"status": res.status.value, "message": res.message, "score": res.score,
                                                 "chosen": res.chosen, "confidence": res.confidence, "recentred": res.recentred,
                                                 "pose": res.pose.tolist(),
                                                 "initial_pose": res.initial_pose.tolist(), "timings_ms": res.timings_ms}, indent=2))
    img = draw_overlay(rgb, K, [(mesh, res.initial_pose, BEFORE_BGR, "before"), (mesh, res.pose, AFTER_BGR, "after")])
    cv2.imwrite(str(out / "overlay.png"), img)
    print(json.dumps({"status": res.status.value, "pose": res.pose.tolist()}))
    return 0


def _cmd_refine_bop(args) -> int:
    from .refine_bop import refine_bop

    rows = refine_bop(_model(args), Path(args.dataset), Path(args.results), Path(args.out), split=args.split,
                      overlay_dir=Path(args.overlays) if args.overlays else None, iterations=args.iterations)
    print(f"wrote {len(rows)} rows to {args.out}")
    return 0


def _cmd_bench_render(args) -> int:
    from .bench import bench_render

    print(json.dumps(bench_render(args.faces, args.repeats, args.threads_render), indent=2))
    return 0


def _cmd_bench_refine(args) -> int:
    from .bench import bench_refine

    print(json.dumps(bench_refine(Path(args.model) if args.model else None, args.repeats, args.iterations), indent=2))
    return 0


def _bench_module():
    """The noise-sweep / BOP benchmarks need the training extras (synthetic scenes, Open3D ICP)."""
    try:
        from scflow2_training import bench_noise
    except ImportError as exc:
        raise SystemExit(f"scflow2 bench noise-sweep/bop need the training extras: pip install torch==2.13.0 "
                         f"'scflow2[train]' (and open3d for the ICP rows): {exc}") from exc
    return bench_noise


def _cmd_bench_noise(args, rest: list[str]) -> int:
    _bench_module().main(rest, prog="scflow2 bench noise-sweep")
    return 0


def _cmd_bench_bop(args, rest: list[str]) -> int:
    _bench_module().main_bop(rest, prog="scflow2 bench bop")
    return 0


def _model_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", help="model folder (default: the bundled model)")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    p.add_argument("--iterations", type=int, default=None, help="refinement iterations (default: the model's)")


def _relocate_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-relocate", action="store_true",
                   help="do not look for a lost object on the depth edges (RefinerConfig.relocate_below = 0): "
                        "saves ~3 refines' time for each estimate the refiner cannot place, e.g. a wrong detection")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="scflow2", description="6D object pose refiner (SCFlow2-Lite).")
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command")
    p = sub.add_parser("demo", help="refine the bundled sample scene; write overlay.png and result.json")
    p.add_argument("--out", required=True)
    _model_args(p)
    p.set_defaults(func=_cmd_demo)
    p = sub.add_parser("refine", help="refine one object pose in one RGB-D image")
    p.add_argument("--rgb", required=True, help="colour image (PNG/JPG)")
    p.add_argument("--depth", required=True, help="depth image (16-bit PNG)")
    p.add_argument("--depth-scale", type=float, default=0.001, help="metres per depth unit (0.001 for mm PNGs)")
    p.add_argument("--K", required=True, help="3x3 intrinsics: JSON file or 9 numbers")
    p.add_argument("--mesh", required=True, help="mesh file (.ply/.obj/.stl)")
    p.add_argument("--mesh-units", choices=["m", "mm"], default="m")
    p.add_argument("--pose", required=True, help="4x4 T_cam_obj: JSON file or 16 numbers")
    p.add_argument("--pose-units", choices=["m", "mm"], default="m", help="units of the pose translation")
    p.add_argument("--mask", help="optional mask image of the object's visible pixels (nonzero = object), e.g. a "
                                  "detector's; re-centres an initial pose that misses it")
    p.add_argument("--out", required=True)
    _model_args(p)
    _relocate_arg(p)
    p.set_defaults(func=_cmd_refine)
    p = sub.add_parser("refine-bop", help="refine every row of a BOP results CSV")
    p.add_argument("--dataset", required=True, help="BOP dataset root (holding test/ and models/)")
    p.add_argument("--results", required=True, help="input BOP results CSV")
    p.add_argument("--out", required=True, help="output BOP results CSV")
    p.add_argument("--split", default="test")
    p.add_argument("--overlays", help="folder for one before/after overlay PNG per image")
    _model_args(p)
    _relocate_arg(p)
    p.set_defaults(func=_cmd_refine_bop)
    bench = sub.add_parser("bench", help="benchmarks").add_subparsers(dest="bench_command", required=True)
    p = bench.add_parser("render", help="median render time of a 128x128 crop and a 640x480 frame")
    p.add_argument("--faces", type=int, default=100_000)
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--threads-render", type=int, default=1, help="ray-casting threads")
    p.set_defaults(func=_cmd_bench_render)
    p = bench.add_parser("refine", help="median end-to-end refine time with its breakdown, and refine_many")
    p.add_argument("--model")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--iterations", type=int, default=8)
    p.set_defaults(func=_cmd_bench_refine)
    p = bench.add_parser("noise-sweep", add_help=False, help="the paper's noise-level table vs ICP (see --help)")
    p.set_defaults(func=_cmd_bench_noise, passthrough=True)
    p = bench.add_parser("bop", add_help=False, help="evaluate a BOP results file before/after refinement")
    p.set_defaults(func=_cmd_bench_bop, passthrough=True)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    if rest and not getattr(args, "passthrough", False):
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    if args.version:
        from . import __version__

        print(__version__)
        return 0
    if not hasattr(args, "func"):
        parser.print_help()
        return 2
    try:
        return args.func(args, rest) if getattr(args, "passthrough", False) else args.func(args)
    except Scflow2Error as exc:  # a clear message, not a traceback
        print(f"scflow2 {args.command}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
