"""Noise-level benchmark of pose refiners on full 640x480 synthetic RGB-D frames of novel meshes,
and a before/after evaluation of a BOP results file.

    python -m scflow2_training.bench_noise --out benchmarks/noise_sweep [--n 40] [--seed 0]
    python -m scflow2_training.bench_noise --quick --out /tmp/ns          (CI size, < 60 s)
    python -m scflow2_training.bench_noise --iteration-sweep --out benchmarks/noise_sweep
    python -m scflow2_training.bench_noise bop --dataset DIR --results IN.csv [--out DIR]

The entry point and public names of the benchmark; the code lives in `scflow2_training.bench`
(protocol, frames, methods, sweep, report, bop_eval), whose package docstring describes the
protocol, the metrics and the conventions.
"""

from __future__ import annotations

from .bench.bop_eval import BopModels, bench_bop, bop_models, evaluate_bop, main_bop
from .bench.frames import (
    Frame, MeshSource, file_sources, frame_estimates, initial_poses, make_frame, make_frames, write_initial_csv,
    zoo_sources,
)
from .bench.methods import (
    IcpMethod, Method, PoseOut, Scflow2Method, build_methods, chain, initial_method, sensor_sigma_m,
)
from .bench.protocol import (
    ADD_THRESHOLD, DEFAULT_METHODS, DEFAULT_N, DEGRADED_MARGIN, FRAME_SEED_TAG, FULL_SIZE, GICP_EPSILON, ICP_METHODS,
    LEVELS, LMO_NAMES, LMO_SYMMETRIC, MIN_VISIB_FRACT, N_BOOTSTRAP, N_MODEL_POINTS, PAPER_INIT_AR, PAPER_REFINED_AR,
    PROTOCOL_CHECK_AR, QUICK_LEVELS, QUICK_METHODS, QUICK_N, SWEEP_ITERATIONS, SWEEP_LEVEL,
)
from .bench.report import bop_markdown, sanity_lines, write_iteration_report, write_sweep_report
from .bench.sweep import aggregate, evaluate_pose, instance_ar, main, parse_args, run_iteration_sweep, run_sweep

__all__ = [
    "ADD_THRESHOLD", "DEFAULT_METHODS", "DEFAULT_N", "DEGRADED_MARGIN", "FRAME_SEED_TAG", "FULL_SIZE", "GICP_EPSILON",
    "ICP_METHODS", "LEVELS", "LMO_NAMES", "LMO_SYMMETRIC", "MIN_VISIB_FRACT", "N_BOOTSTRAP", "N_MODEL_POINTS",
    "PAPER_INIT_AR", "PAPER_REFINED_AR", "PROTOCOL_CHECK_AR", "QUICK_LEVELS", "QUICK_METHODS", "QUICK_N",
    "SWEEP_ITERATIONS", "SWEEP_LEVEL",
    "BopModels", "Frame", "IcpMethod", "MeshSource", "Method", "PoseOut", "Scflow2Method",
    "aggregate", "bench_bop", "bop_markdown", "bop_models", "build_methods", "chain", "evaluate_bop", "evaluate_pose",
    "file_sources", "frame_estimates", "initial_method", "initial_poses", "instance_ar", "main", "main_bop",
    "make_frame", "make_frames", "parse_args", "run_iteration_sweep", "run_sweep", "sanity_lines", "sensor_sigma_m",
    "write_initial_csv", "write_iteration_report", "write_sweep_report", "zoo_sources",
]

if __name__ == "__main__":
    main()
