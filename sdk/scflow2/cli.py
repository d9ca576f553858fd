"""Command line: `scflow2 <command>` (or `python -m scflow2 <command>`). Each command is a thin
layer over the public API.

    scflow2 demo [--out DIR]                    bundled sample scene, overlay + JSON
    scflow2 refine --rgb --depth --K --mesh --pose [--out DIR]
    scflow2 refine-bop --dataset DIR --results IN.csv [--out OUT.csv | DIR] [--engine local | ray]
    scflow2 track --frames DIR [--K CAM] --mesh MESH [--pose POSE] [--out DIR]
    scflow2 bench render | refine | noise-sweep | bop

Poses written by the CLI are T_cam_obj in metres, whatever the input's units.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .cli_files import CliInputError
from .errors import InputError, Scflow2Error

EXIT_OK = 0  # every object's status is OK
EXIT_ERROR = 1  # the SDK rejected an input or the model, or an output could not be written
EXIT_USAGE = 2  # a bad flag, or an input file that cannot be read (as argparse)
EXIT_NOT_OK = 3  # refined, but some object's status is not OK (see --exit-zero)
EXIT_INTERRUPTED = 130  # Ctrl-C: refine-bop's output holds the images done so far
DEFAULT_OUT = Path("scflow2_out")
EXIT_CODES = f"""exit status: {EXIT_OK} every object's status is ok; {EXIT_NOT_OK} refined, but some status is not ok
(--exit-zero: {EXIT_OK}); {EXIT_USAGE} bad flag or unreadable / malformed input file; {EXIT_ERROR} input or model
rejected by the refiner, or output not writable. Output poses are T_cam_obj in metres."""
EXIT_CODES_TRACK = f"""exit status: {EXIT_OK} every frame processed (each frame's status in poses.jsonl); {EXIT_USAGE} bad flag or
unreadable / malformed input file or frame (the lines before it are kept); {EXIT_ERROR} model rejected, or output not
writable."""


_API_TO_FLAGS = (("pass units='mm'", "pass --mesh-units mm"), ("mask=", "--mask"))  # hints as a CLI user types them


def _cli_terms(message: str) -> str:
    for api, flag in _API_TO_FLAGS:
        message = message.replace(api, flag)
    return message


class _HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Shows each option's default, except where there is none to show (required, unset, off)."""

    def _get_help_string(self, action):
        if action.required or action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)


def _config(args):
    """The RefinerConfig of the refine options (--no-relocate, --network-below)."""
    from . import RefinerConfig

    kw = {"relocate_below": 0.0} if getattr(args, "no_relocate", False) else {}
    if getattr(args, "network_below", None) is not None:
        kw["network_below"] = args.network_below
    return RefinerConfig(**kw)


def _model(args):
    from . import PoseRefiner, default_model_dir

    return PoseRefiner.from_onnx(args.model or default_model_dir(), threads=args.threads, config=_config(args))


def _exit_status(all_ok: bool, args) -> int:
    return EXIT_OK if all_ok or args.exit_zero else EXIT_NOT_OK


def _cmd_demo(args) -> int:
    from .demo import run_demo

    out = Path(args.out)
    r = run_demo(out, Path(args.model) if args.model else None, threads=args.threads, iterations=args.iterations)
    print(f"status {r['status']}: ADD {r['before']['add_mm']:.1f} -> {r['after']['add_mm']:.1f} mm, "
          f"rotation {r['before']['rot_deg']:.2f} -> {r['after']['rot_deg']:.2f} deg, "
          f"{r['timings_ms']['total']:.0f} ms; wrote {out / 'overlay.png'} and {out / 'result.json'}")
    return EXIT_OK


def _refine_inputs(args):
    """The refine command's files -> (rgb, depth metres, Camera, PreparedMesh, PoseInput, mask)."""
    import cv2

    from .cli_files import depth_scale, read_camera, read_image, read_pose, read_rgbd
    from .render import PreparedMesh

    if args.old_depth_scale is not None:
        raise CliInputError("--depth-scale (metres per unit) is replaced by --depth-scale-mm, millimetres per unit as "
                            f"BOP defines it: --depth-scale {args.old_depth_scale:g} is --depth-scale-mm "
                            f"{args.old_depth_scale * 1000:g}.")
    camera = read_camera(args.K, "--K", im_id=args.im_id)
    scale_mm, source = depth_scale(args.depth_scale_mm, camera)
    pose = read_pose(args.pose, "--pose", args.pose_units, im_id=args.im_id, obj_id=args.obj_id, index=args.pose_index)
    rgb, depth = read_rgbd(args.rgb, args.depth, (scale_mm, source))
    mask = None if args.mask is None else read_image(args.mask, "--mask", cv2.IMREAD_GRAYSCALE)
    if mask is not None and mask.shape[:2] != rgb.shape[:2]:
        raise CliInputError(f"--mask is {mask.shape[1]}x{mask.shape[0]} but --rgb is {rgb.shape[1]}x{rgb.shape[0]}; "
                            "pass an image registered to the colour image.")
    try:
        mesh = PreparedMesh(args.mesh, units=args.mesh_units)
    except InputError as exc:
        raise CliInputError(f"--mesh: {_cli_terms(str(exc))}") from None
    return rgb, depth, camera, mesh, pose, mask, scale_mm


def _cmd_refine(args) -> int:
    import cv2

    from . import Status
    from .cli_files import depth_scale_note
    from .overlay import AFTER_BGR, BEFORE_BGR, draw_overlay

    rgb, depth, camera, mesh, pose, mask, scale_mm = _refine_inputs(args)
    if pose.rotation_deviation > 1e-12:
        print(f"note: --pose rotation deviates from orthonormal by {pose.rotation_deviation:.1e}; projected onto SO(3).",
              file=sys.stderr)
    note = depth_scale_note(depth, camera.K, pose.T_cam_obj, scale_mm)
    if note:
        print(note, file=sys.stderr)
    res = _model(args).refine(rgb, depth, camera.K, mesh, pose.T_cam_obj, iterations=args.iterations, mask=mask)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    chosen = getattr(res.chosen, "value", res.chosen)
    from .bop import pose_to_bop

    bop_pose = pose_to_bop(res.pose)
    (out / "result.json").write_text(json.dumps({
        "status": res.status.value, "message": res.message, "score": res.score, "chosen": chosen,
        "confidence": res.confidence, "recentred": res.recentred, "pose_units": "m", "pose": res.pose.tolist(),
        "pose_bop_mm": bop_pose, "initial_pose": res.initial_pose.tolist(),
        "input_rotation_deviation": pose.rotation_deviation, "timings_ms": res.timings_ms}, indent=2))
    img = draw_overlay(rgb, camera.K, [(mesh, res.initial_pose, BEFORE_BGR, "before"),
                                       (mesh, res.pose, AFTER_BGR, "after", res.status.value)])
    cv2.imwrite(str(out / "overlay.png"), img)
    print(json.dumps({"status": res.status.value, "pose_units": "m", "pose": res.pose.tolist()}))
    if res.status != Status.OK:
        print(f"scflow2 refine: status {res.status.value} (chosen {chosen}): {_cli_terms(res.message)}", file=sys.stderr)
    return _exit_status(res.status == Status.OK, args)


def _refine_bop_engine(args):
    """--engine local: the PoseRefiner itself; ray: a RayEngine of the same model and settings."""
    if args.engine == "local":
        if args.address is not None or args.workers is not None:
            raise CliInputError("--address and --workers apply to --engine ray; add --engine ray or drop them.")
        return _model(args)
    from . import default_model_dir
    from .engines import RayEngine

    return RayEngine(args.model or default_model_dir(), _config(args), threads=args.threads or 1, address=args.address,
                     workers=args.workers)


def _cmd_refine_bop(args) -> int:
    from .refine_bop import refined_name, report_path, run_refine_bop

    results = Path(args.results)
    out = DEFAULT_OUT / refined_name(results) if args.out is None else Path(args.out)
    if out.suffix.lower() != ".csv":
        out = out / refined_name(results)
    try:
        engine = _refine_bop_engine(args)
        run = run_refine_bop(engine, Path(args.dataset), results, out, split=args.split,
                             overlay_dir=Path(args.overlays) if args.overlays else None, iterations=args.iterations,
                             resume=not args.no_resume)
    except InputError as exc:  # errors inside an image are reported per row; these are the dataset's and the CSV's
        raise CliInputError(str(exc)) from None
    print(f"{run.summary()}; wrote {out} and {report_path(out)}")
    for line in run.details():
        print(line)
    if run.interrupted:
        return EXIT_INTERRUPTED
    return _exit_status(run.all_ok, args)


def _cmd_bench_render(args) -> int:
    from .bench import bench_render

    print(json.dumps(bench_render(args.faces, args.repeats, args.threads_render), indent=2))
    return EXIT_OK


def _cmd_bench_refine(args) -> int:
    from .bench import bench_refine

    print(json.dumps(bench_refine(Path(args.model) if args.model else None, args.repeats, args.iterations, quiet=False),
                     indent=2))
    return EXIT_OK


def _bench_module():
    """The noise-sweep / BOP benchmarks need the training extras (synthetic scenes, Open3D ICP)."""
    try:
        from scflow2_training import bench_noise
    except ImportError as exc:
        raise SystemExit(f"scflow2 bench noise-sweep/bop need the training extras: pip install torch==2.13.0 --index-url "
                         f"https://download.pytorch.org/whl/cpu, then 'scflow2[train]' (and open3d for the ICP rows): {exc}") from exc
    return bench_noise


def _cmd_bench_noise(args, rest: list[str]) -> int:
    _bench_module().main(rest, prog="scflow2 bench noise-sweep")
    return EXIT_OK


def _cmd_bench_bop(args, rest: list[str]) -> int:
    _bench_module().main_bop(rest, prog="scflow2 bench bop")
    return EXIT_OK


def _model_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", help="model folder (default: the bundled model)")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads per session (default: one pool "
                                                             "of min(2, cores) threads shared by all sessions)")
    p.add_argument("--iterations", type=int, default=None, help="refinement iterations (default: the model's "
                                                                "default_iterations)")


def _score(text: str) -> float:
    """argparse type: a score in [0, 1]."""
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"must be a score in [0, 1], got {text!r}")
    return v


def _refine_args(p: argparse.ArgumentParser) -> None:
    from .refine.config import RefinerConfig

    _model_args(p)
    p.add_argument("--no-relocate", action="store_true",
                   help="do not look for a lost object on the depth edges (RefinerConfig.relocate_below = 0): "
                        "saves ~3 refines' time for each estimate the refiner cannot place, e.g. a wrong detection")
    p.add_argument("--network-below", type=_score, default=RefinerConfig().network_below,
                   help="polish the input first and run the network only where that scores below this "
                        "(RefinerConfig.network_below; 0: always the network, before any polish): 0.8 takes about a "
                        "third of 0's median time for errors up to 10 deg / 10 mm, and loses up to 0.65 BOP AR at "
                        "10-20 deg / mm (benchmarks/DECISIONS.md)")
    p.add_argument("--exit-zero", action="store_true",
                   help=f"exit {EXIT_OK} even when some status is not ok (default: exit {EXIT_NOT_OK} then)")


def _add_refine(sub) -> None:
    p = sub.add_parser("refine", help="refine one object pose in one RGB-D image", formatter_class=_HelpFormatter,
                       allow_abbrev=False, epilog=EXIT_CODES, description="""\
Refine one object's pose. Writes OUT/result.json (status, message, chosen, score, "pose": 4x4
T_cam_obj in metres, "pose_bop_mm": cam_R_m2c / cam_t_m2c in mm) and OUT/overlay.png; prints
{"status", "pose_units": "m", "pose"}. --K and --pose take a file path or the value inline.""")
    p.add_argument("--rgb", required=True, help="colour image (PNG/JPG)")
    p.add_argument("--depth", required=True, help="depth image (16-bit PNG), registered to --rgb")
    p.add_argument("--depth-scale-mm", type=float, default=None,
                   help="millimetres per depth unit, as BOP's depth_scale (1 for a PNG in mm, 0.1 for YCB-V and T-LESS); "
                        "default: the --K camera file's depth_scale, else 1")
    p.add_argument("--depth-scale", dest="old_depth_scale", type=float, default=None, help=argparse.SUPPRESS)
    p.add_argument("--K", "--camera", dest="K", required=True,
                   help="intrinsics: a 3x3 matrix (nested JSON or 9 numbers, file or inline) or BOP camera JSON "
                        "(camera.json {fx, fy, cx, cy, depth_scale}, a scene_camera.json entry {cam_K, depth_scale}, or a "
                        "whole scene_camera.json with --im-id)")
    p.add_argument("--im-id", type=int, default=None, help="image id picking the entry of a whole scene_camera.json / "
                                                           "scene_gt.json (default: the only one)")
    p.add_argument("--mesh", required=True, help="mesh file (.ply/.obj/.stl)")
    p.add_argument("--mesh-units", choices=["m", "mm"], default="m", help="units of the mesh vertices (BOP models: mm)")
    p.add_argument("--pose", required=True,
                   help="initial T_cam_obj (x_cam = R x_obj + t): a 4x4 or 3x4 [R | t] (nested JSON or 16 / 12 numbers, "
                        "row-major; t in --pose-units), or BOP JSON in mm: {cam_R_m2c, cam_t_m2c}, one image's list of "
                        "them, or a whole scene_gt.json with --im-id")
    p.add_argument("--pose-units", choices=["m", "mm"], default="m",
                   help="units of a matrix pose's translation (BOP JSON is always mm); the output is metres")
    p.add_argument("--obj-id", type=int, default=None, help="object id picking a BOP pose from a list (default: the only one)")
    p.add_argument("--pose-index", type=int, default=None, help="position (0-based) of the BOP pose in the image's list, "
                                                                "for an object listed more than once")
    p.add_argument("--mask", help="optional mask image of the object's visible pixels (nonzero = object), e.g. a "
                                  "detector's; re-centres an initial pose that misses it")
    p.add_argument("--out", default=str(DEFAULT_OUT / "refine"), help="output folder")
    _refine_args(p)
    p.set_defaults(func=_cmd_refine)


def _add_refine_bop(sub) -> None:
    p = sub.add_parser("refine-bop", help="refine every row of a BOP results CSV", formatter_class=_HelpFormatter,
                       allow_abbrev=False, epilog=EXIT_CODES, description="""\
Refine every row of a BOP results CSV. Writes OUT.csv (BOP's columns, unchanged) and beside it
OUT.report.csv (scene_id, im_id, obj_id, status, chosen, score, image_time_s, moved_mm,
rotated_deg, message per row); prints moved / kept / not-OK counts. Rows are written as their
images finish and OUT.done.jsonl records them: a re-run with the same --out skips the images
done; an image that cannot be read keeps its input poses (status error, with the reason); Ctrl-C
leaves the images done so far (exit 130).""")
    p.add_argument("--dataset", required=True, help="BOP dataset root (holding SPLIT/ and models/)")
    p.add_argument("--results", required=True, help="input BOP results CSV (METHOD_DATASET-SPLIT.csv)")
    p.add_argument("--out", default=None, help="output BOP CSV, or a folder to write METHOD-scflow2_DATASET-SPLIT.csv into "
                                               f"(default: {DEFAULT_OUT}/METHOD-scflow2_DATASET-SPLIT.csv)")
    p.add_argument("--split", default="test", help="the dataset's split folder")
    p.add_argument("--overlays", help="folder for one before/after overlay PNG per image, each object tagged with its id "
                                      "and status (default: none)")
    p.add_argument("--engine", choices=["local", "ray"], default="local",
                   help="local: refine here, one image after another; ray: one task per image on a Ray cluster's "
                        "workers (needs pip install 'scflow2[ray]')")
    p.add_argument("--address", default=None, help="--engine ray: a running cluster, HEAD_IP:6379 or 'auto' "
                                                   "(default: start a local one on this machine)")
    p.add_argument("--workers", type=int, default=None, help="--engine ray: workers, each one refiner with --threads "
                                                             "threads (1 unless given) (default: the cluster's CPUs / "
                                                             "--threads)")
    p.add_argument("--no-resume", action="store_true",
                   help="refine every image again (default: skip the images OUT.done.jsonl records as done)")
    _refine_args(p)
    p.set_defaults(func=_cmd_refine_bop)


def _add_bench(sub) -> None:
    bench = sub.add_parser("bench", help="benchmarks", formatter_class=_HelpFormatter).add_subparsers(
        dest="bench_command", required=True)
    p = bench.add_parser("render", help="median render time of a 128x128 crop and a 640x480 frame",
                         formatter_class=_HelpFormatter)
    p.add_argument("--faces", type=int, default=100_000, help="faces of the benchmark mesh")
    p.add_argument("--repeats", type=int, default=30, help="renders timed per case")
    p.add_argument("--threads-render", type=int, default=1, help="ray-casting threads")
    p.set_defaults(func=_cmd_bench_render)
    p = bench.add_parser("refine", help="median end-to-end refine time with its breakdown, and refine_many",
                         formatter_class=_HelpFormatter)
    p.add_argument("--model", help="model folder (default: the bundled model)")
    p.add_argument("--repeats", type=int, default=20, help="refines timed per onnxruntime setting")
    p.add_argument("--iterations", type=int, default=None, help="refinement iterations (default: the model's "
                                                                "default_iterations)")
    p.set_defaults(func=_cmd_bench_refine)
    p = bench.add_parser("noise-sweep", add_help=False, help="the paper's noise-level table vs ICP (see --help)")
    p.set_defaults(func=_cmd_bench_noise, passthrough=True)
    p = bench.add_parser("bop", add_help=False, help="evaluate a BOP results file before/after refinement")
    p.set_defaults(func=_cmd_bench_bop, passthrough=True)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="scflow2", description="6D object pose refiner (SCFlow2-Lite).", epilog=EXIT_CODES,
                                     formatter_class=_HelpFormatter, allow_abbrev=False)
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command")
    p = sub.add_parser("demo", help="refine the bundled sample scene; write overlay.png and result.json",
                       formatter_class=_HelpFormatter, allow_abbrev=False)
    p.add_argument("--out", default=str(DEFAULT_OUT / "demo"), help="output folder")
    _model_args(p)
    p.set_defaults(func=_cmd_demo)
    _add_refine(sub)
    _add_refine_bop(sub)
    from .cli_track import add_track_parser

    add_track_parser(sub, _HelpFormatter, EXIT_CODES_TRACK)
    _add_bench(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    if rest and not getattr(args, "passthrough", False):
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    if args.version:
        from . import __version__

        print(__version__)
        return EXIT_OK
    if not hasattr(args, "func"):
        parser.print_help()
        return EXIT_USAGE
    try:
        return args.func(args, rest) if getattr(args, "passthrough", False) else args.func(args)
    except CliInputError as exc:  # a clear message, not a traceback
        print(f"scflow2 {args.command}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except Scflow2Error as exc:
        print(f"scflow2 {args.command}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except OSError as exc:
        print(f"scflow2 {args.command}: {exc}", file=sys.stderr)
        return EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())
