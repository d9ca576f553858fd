"""Micro-benchmarks of runtime stages (not timed tests): `scflow2 bench render`."""

from __future__ import annotations

import json
import time

import numpy as np
import trimesh

from .geometry.se3 import make_pose, random_rotation
from .render import PreparedMesh, render, set_render_threads


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm-up (BVH build, caches)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000)
    return float(np.median(times))


def bench_render(faces: int = 100_000, repeats: int = 30, threads: int = 1) -> dict[str, float]:
    """Median render time (ms) of a bumpy sphere of at least `faces` faces filling a 128^2
    crop and seen in a 640x480 frame: with shading (RGB + geometry, the refiner's crop render)
    and geometry only (shade=False: polish, score, grid renders). Rays are cast on `threads`
    threads (embreex itself is single-threaded)."""
    set_render_threads(threads)
    n = int(np.sqrt(max(faces, 8) / 4))
    while len((mesh := trimesh.creation.uv_sphere(radius=0.08, count=[n, n])).faces) < faces:
        n += 1
    rng = np.random.default_rng(0)
    verts = mesh.vertices * (1 + 0.15 * np.sin(5 * mesh.vertices[:, :1] / 0.08))
    pm = PreparedMesh(trimesh.Trimesh(verts, mesh.faces, process=False))
    T = make_pose(random_rotation(rng), [0.0, 0.0, 0.6])
    f = 0.6 * 128 / (1.1 * 2 * 0.08 * 1.15)
    K_crop = np.array([[f, 0, 63.5], [0, f, 63.5], [0, 0, 1]])
    K_full = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
    return {
        "faces": float(len(mesh.faces)),
        "threads": float(threads),
        "crop_128_ms": _median_ms(lambda: render(pm, K_crop, T, (128, 128)), repeats),
        "full_640x480_ms": _median_ms(lambda: render(pm, K_full, T, (480, 640)), repeats),
        "crop_128_geometry_ms": _median_ms(lambda: render(pm, K_crop, T, (128, 128), shade=False), repeats),
        "full_640x480_geometry_ms": _median_ms(lambda: render(pm, K_full, T, (480, 640), shade=False), repeats),
    }


SETTINGS = {"default": (None, "all"), "threads=1,opt=all": (1, "all"), "threads=1,opt=basic": (1, "basic"),
            "threads=2,opt=all": (2, "all")}


def bench_refine(model_dir=None, repeats: int = 20, iterations: int | None = None, setting: str | None = None,
                 quiet: bool = True) -> dict:
    """Median end-to-end `refine` on the 640x480 demo frame with the stage breakdown, and
    `refine_many` throughput for 8 objects. iterations: None = the model's default_iterations;
    setting: one of SETTINGS, measured in this process; None = every setting, each in a fresh
    subprocess (onnxruntime's thread pools are fixed per process: the default shared pool and
    per-session pools cannot be compared in one); quiet: False = a progress line per setting
    on stderr."""
    if iterations is None:
        from . import default_model_dir
        from .refine.manifest import load_manifest

        iterations = load_manifest(model_dir or default_model_dir()).default_iterations
    if setting is None:
        import subprocess
        import sys

        out: dict = {"iterations": iterations, "repeats": repeats, "settings": {}}
        t0 = time.perf_counter()
        for k, name in enumerate(SETTINGS, start=1):
            if not quiet:
                print(f"bench refine: setting {k}/{len(SETTINGS)} {name!r} ({repeats} refines of {iterations} iterations, "
                      f"then refine_many), {time.perf_counter() - t0:.0f} s so far", file=sys.stderr, flush=True)
            cmd = [sys.executable, "-c", "import json, sys; from scflow2.bench import bench_refine; "
                   f"print(json.dumps(bench_refine({str(model_dir) if model_dir else None!r}, {repeats}, {iterations}, {name!r})))"]
            res = json.loads(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1])
            out["settings"][f"{name} ({res['threads']})"] = res["refine_ms"]
            if name == "default":
                out.update({k: res[k] for k in ("refine_many_8_ms", "refine_many_objects_per_s", "rescue")})
        return out
    import onnxruntime as ort

    from . import PoseRefiner, RefinerConfig, default_model_dir
    from .demo import sample_frame
    from .refine.graphs import Graphs
    from .refine.manifest import load_manifest

    threads, level = SETTINGS[setting]
    levels = {"all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL, "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC}
    folder = model_dir or default_model_dir()
    f = sample_frame(0)
    manifest = load_manifest(folder)
    graphs = Graphs(folder, manifest, threads=threads, opt_level=levels[level])
    # the network on every call: it is what the settings change
    ref = PoseRefiner(folder, graphs, manifest, RefinerConfig(network_below=0.0))
    ref.refine(f.rgb, f.depth, f.K, f.mesh, f.T_init, iterations=iterations)  # warm-up
    runs = [ref.refine(f.rgb, f.depth, f.K, f.mesh, f.T_init, iterations=iterations).timings_ms for _ in range(repeats)]
    out = {"setting": setting, "threads": graphs.threads, "iterations": iterations,
           "refine_ms": {k: float(np.median([r.get(k, 0.0) for r in runs])) for k in runs[0]}}  # (0: a stage that did not run)
    poses = [f.T_init] * 8
    ref.refine_many(f.rgb, f.depth, f.K, [f.mesh] * 8, poses, iterations=iterations)
    times = []
    for _ in range(max(3, repeats // 4)):
        t0 = time.perf_counter()
        ref.refine_many(f.rgb, f.depth, f.K, [f.mesh] * 8, poses, iterations=iterations)
        times.append(time.perf_counter() - t0)
    out["refine_many_8_ms"] = float(np.median(times) * 1000)
    out["refine_many_objects_per_s"] = float(8 / np.median(times))
    if setting == "default":
        out["rescue"] = _bench_rescue(ref, f, iterations, max(5, repeats // 2))
    return out


def _bench_rescue(ref, f, iterations: int, repeats: int) -> dict:
    """Cost of the multi-start rescue where it runs: refine from 45 deg / 20 mm off (a start
    whose first pick scores below RefinerConfig.multistart_below for the bundled model;
    test_multistart_rescues_a_wrong_basin), with and without the rescue."""
    from dataclasses import replace

    from . import PoseRefiner
    from .geometry import perturb_pose

    T0 = perturb_pose(f.T_gt, 45.0, 0.02, np.random.default_rng(17))
    out = {"start": "demo frame, 45 deg / 20 mm from the ground truth (seed 17)"}
    for key, below in (("with_rescue", ref.config.multistart_below), ("without_rescue", 0.0)):
        r2 = PoseRefiner(ref.folder, ref.graphs, ref.manifest, replace(ref.config, multistart_below=below))  # same sessions
        runs = [r2.refine(f.rgb, f.depth, f.K, f.mesh, T0, iterations=iterations) for _ in range(repeats)]
        out[key] = {"total_ms": float(np.median([r.timings_ms["total"] for r in runs])), "chosen": runs[-1].chosen.value}
        if "multistart" in runs[-1].timings_ms:
            out[key]["multistart_ms"] = float(np.median([r.timings_ms["multistart"] for r in runs]))
    return out
