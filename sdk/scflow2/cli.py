"""Command line: `scflow2 <command>`. Each command is a thin layer over the public API."""

from __future__ import annotations

import argparse
import json
import sys


def _cmd_bench_render(args: argparse.Namespace) -> int:
    from .bench import bench_render

    print(json.dumps(bench_render(args.faces, args.repeats, args.threads), indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="scflow2", description="6D object pose refiner (SCFlow2-Lite).")
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command")
    bench = sub.add_parser("bench", help="benchmarks").add_subparsers(dest="bench_command", required=True)
    p = bench.add_parser("render", help="median render time of a 128x128 crop and a 640x480 frame")
    p.add_argument("--faces", type=int, default=100_000)
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--threads", type=int, default=1, help="ray-casting threads")
    p.set_defaults(func=_cmd_bench_render)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.version:
        from . import __version__

        print(__version__)
        return 0
    if not hasattr(args, "func"):
        parser.print_help()
        return 2
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
