"""refine-bop's throughput on a written synthetic BOP dataset: the local engine, Ray with 1 and 2
workers, Ray's per-task overhead, and a projection of whole-dataset jobs onto more cores.

    python -m scflow2_training.bench.scale_out --images 200 --out benchmarks/scale_out [--data DIR]

Writes OUT/README.md (the report, its command first) and OUT/scale_out.json (the raw numbers).
The dataset (`data.bop_writer`) is written to --data unless it already holds as many images.
Projection: a job of E estimates on N cores takes T(N) = start + E / (N * r1 * eff), with r1 the
estimates/s of one Ray worker (one core) and eff = r2 / (2 r1) the efficiency measured at 2 workers.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Sequence

import numpy as np

import scflow2
from scflow2.bop import BopDataset
from scflow2.refine_bop import BopJob, run_refine_bop

JOBS = (("YCB-V BOP19 targets", 4123, 900), ("several hypotheses per instance", 40_000, 900))  # (name, estimates, images)
CORES = (8, 64)
PING_ROUNDS = 200
ORDER = ("local", "local_1t", "ray_1", "ray_2")
NOTE = ("Ray's workers refined faster than the same one-thread refiner in this process (refine s above); Ray starts its"
        ' workers with OMP_NUM_THREADS=1, which this process does not set, and in a shorter check (60 estimates, alternating'
        ' in one script) the two refined equally fast: read that gap as noise of the shared machine, not as a gain from Ray.'
        ' What Ray adds is the per-task overhead below and the scaling across workers.')


def _code_digest() -> str:
    """sha1 of the refiner's sources: a Ray worker started later imports them anew."""
    h = hashlib.sha1()
    for path in sorted(Path(scflow2.__file__).parent.rglob("*.py")):
        h.update(path.read_bytes())
    return h.hexdigest()[:12]


def _dataset(data: Path, images: int, objects: int, hypotheses: int, seed: int) -> Path:
    """The results CSV of a dataset of `images` images in `data`, written when absent."""
    from ..data.bop_writer import RESULTS_NAME, write_bop_dataset

    results = data / "inits" / RESULTS_NAME
    if results.is_file() and len(BopDataset(data).im_ids(1)) == images:
        return results
    return write_bop_dataset(data, images, objects, seed, hypotheses).results


def _timed_run(engine, data: Path, results: Path, out: Path) -> dict:
    t0 = time.perf_counter()
    run = run_refine_bop(engine, data, results, out, resume=False)
    wall = time.perf_counter() - t0
    per_image = {(r.scene_id, r.im_id): r.image_time_s for r in run.reports}
    busy = float(sum(per_image.values()))
    n = len(run.reports)
    return {"wall_s": wall, "estimates": n, "images": len(per_image), "estimates_per_s": n / wall,
            "refine_s_sum": busy, "not_refined": sum(r.status == "error" for r in run.reports),
            "poses": [e.T_cam_obj.tolist() for e in run.estimates]}


def _ping_s(ray, data: Path) -> dict:
    """Round trip of a no-op actor call (submit, run, return), median and 90th percentile, seconds."""
    from scflow2.engines import ImageWorker

    @ray.remote(num_cpus=1)
    class Noop:
        def ping(self) -> int:
            return 0

    a = Noop.remote()
    ray.get(a.ping.remote())
    times = []
    for _ in range(PING_ROUNDS):
        t0 = time.perf_counter()
        ray.get(a.ping.remote())
        times.append(time.perf_counter() - t0)
    ray.kill(a)
    t0 = time.perf_counter()  # one image worker's start: process, model and onnxruntime sessions
    w = ray.remote(num_cpus=1)(ImageWorker).remote(str(scflow2.default_model_dir()), scflow2.RefinerConfig(), 1, BopJob(data))
    ray.get(w.ping.remote())
    start = time.perf_counter() - t0
    ray.kill(w)
    return {"noop_round_trip_median_s": float(np.median(times)), "noop_round_trip_p90_s": float(np.percentile(times, 90)),
            "worker_start_s": start}


def _mean_runs(pair: list[dict]) -> dict:
    """Two timed runs of one engine -> their mean (estimates/s from the mean wall time) and both walls."""
    out = {k: float(np.mean([r[k] for r in pair])) for k in ("wall_s", "refine_s_sum")}
    out.update({k: pair[0][k] for k in ("estimates", "images", "not_refined")}, walls_s=[r["wall_s"] for r in pair],
               estimates_per_s=pair[0]["estimates"] / out["wall_s"],
               max_pose_diff_vs_local=max(r["max_pose_diff_vs_local"] for r in pair))
    out["overhead_per_image_s"] = (out["wall_s"] - out["refine_s_sum"]) / out["images"]
    return out


def measure(data: Path, results: Path, work: Path) -> dict:
    """Each engine run twice, in ORDER and back (ABCDDCBA), so that a load that drifts over the run
    weighs on each alike; the refine code's digest is recorded before and after."""
    import ray

    from scflow2.engines import RayEngine

    load0 = os.getloadavg()
    code0 = _code_digest()
    t0 = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, logging_level="warning")
    ray_start = time.perf_counter() - t0
    engines = {"local": scflow2.PoseRefiner.from_onnx(scflow2.default_model_dir()),
               "local_1t": scflow2.PoseRefiner.from_onnx(scflow2.default_model_dir(), threads=1),
               "ray_1": RayEngine(scflow2.default_model_dir(), workers=1),
               "ray_2": RayEngine(scflow2.default_model_dir(), workers=2)}
    timed: dict[str, list[dict]] = {k: [] for k in engines}
    try:
        overhead = _ping_s(ray, data)
        for key in (*ORDER, *reversed(ORDER)):
            timed[key].append(_timed_run(engines[key], data, results, work / f"{key}.csv"))
    finally:
        ray.shutdown()
    ref = np.asarray(timed["local"][0]["poses"])
    for pair in timed.values():
        for r in pair:
            r["max_pose_diff_vs_local"] = float(np.abs(np.asarray(r.pop("poses")) - ref).max())
    runs = {k: _mean_runs(v) for k, v in timed.items()}
    overhead["ray_init_s"] = ray_start
    overhead["ray_1_minus_local_1t_per_image_s"] = (runs["ray_1"]["wall_s"] - runs["local_1t"]["wall_s"]) / runs["ray_1"]["images"]
    return {"runs": runs, "overhead": overhead, "refine_code_sha1": [code0, _code_digest()], "loadavg_before": load0,
            "loadavg_after": os.getloadavg(),
            "cpu_count": os.cpu_count(), "python": platform.python_version(), "ray": ray.__version__,
            "projection": project(runs, overhead)}


def project(runs: dict, overhead: dict) -> dict:
    """T(N) = start + E / (N r1 eff) for each job and core count (see the module docstring)."""
    r1, r2 = runs["ray_1"]["estimates_per_s"], runs["ray_2"]["estimates_per_s"]
    eff = min(r2 / (2 * r1), 1.0)
    start = overhead["ray_init_s"] + overhead["worker_start_s"]
    out = {"r1_estimates_per_s": r1, "efficiency_at_2": eff, "start_s": start, "jobs": []}
    for name, estimates, images in JOBS:
        for n in CORES:
            t = start + estimates / (n * r1 * eff)
            out["jobs"].append({"job": name, "estimates": estimates, "images": images, "cores": n, "hours": t / 3600,
                                "minutes": t / 60, "estimates_per_s": estimates / t})
    out["jobs_local_one_process"] = [{"job": name, "estimates": e, "hours": e / runs["local"]["estimates_per_s"] / 3600}
                                     for name, e, _ in JOBS]
    return out


def report(res: dict, command: str) -> str:
    runs, ov, pr = res["runs"], res["overhead"], res["projection"]
    r = runs["local"]
    lines = ["# refine-bop scale-out: local engine and Ray", "", f"`{command}`", "",
             f"{r['images']} images, {r['estimates']} estimates of the synthetic BOP writer (`scflow2_training.data.bop_writer`: "
             "one annotated novel object per 640 x 480 frame, each estimate 10 deg / 10 mm off its ground truth), default "
             f"model and settings, {res['cpu_count']} CPU cores, Python {res['python']}, Ray {res['ray']}. The machine was "
             f"shared with other work while measured (load average {res['loadavg_before'][0]:.1f} before, "
             f"{res['loadavg_after'][0]:.1f} after, on {res['cpu_count']} cores), so absolute times are noisy: compare the "
             "engines by their ratios within this run.", "",
             "| engine | workers | wall s (2 runs) | estimates/s | x local | refine s (sum of image times) | max pose diff vs local |",
             "|---|---|---|---|---|---|---|"]
    for key, label, w in (("local", "local (default: onnxruntime pool of 2 threads)", "-"),
                          ("local_1t", "local --threads 1", "-"), ("ray_1", "ray (1 thread per worker)", "1"),
                          ("ray_2", "ray (1 thread per worker)", "2")):
        x = runs[key]
        lines.append(f"| {label} | {w} | {x['walls_s'][0]:.1f}, {x['walls_s'][1]:.1f} | {x['estimates_per_s']:.2f} | "
                     f"{x['estimates_per_s'] / r['estimates_per_s']:.2f} | {x['refine_s_sum']:.1f} | "
                     f"{x['max_pose_diff_vs_local']:.1e} |")
    one = runs["local_1t"]["estimates_per_s"]
    same = "unchanged" if res["refine_code_sha1"][0] == res["refine_code_sha1"][1] else "CHANGED (see max pose diff)"
    lines += ["", f"Each engine ran twice, in the order {', '.join(ORDER)} and back (wall s: both runs; estimates/s and "
              "refine s: their mean), so that a load drifting over the run weighs on each alike; the refiner's code was "
              f"{same} over the run. `local --threads 1` is the like-for-like baseline of one Ray worker (one onnxruntime "
              f"thread each): on this loaded machine it is {one / r['estimates_per_s']:.2f}x the default pool of 2 threads. "
              f"Against it, Ray with 1 worker gives {runs['ray_1']['estimates_per_s'] / one:.2f}x, with 2 workers "
              f"{runs['ray_2']['estimates_per_s'] / one:.2f}x.",
              "", NOTE, "", "Ray's overhead:", "",
              f"- a no-op actor call's round trip: median {ov['noop_round_trip_median_s'] * 1e3:.2f} ms, "
              f"90th percentile {ov['noop_round_trip_p90_s'] * 1e3:.2f} ms;",
              f"- per image, wall time minus refinement time: local {runs['local']['overhead_per_image_s'] * 1e3:.0f} ms, "
              f"Ray with 1 worker {runs['ray_1']['overhead_per_image_s'] * 1e3:.0f} ms (includes the workers' start, "
              "the task round trips and writing the output);",
              f"- Ray with 1 worker against local --threads 1, wall time per image: "
              f"{ov['ray_1_minus_local_1t_per_image_s'] * 1e3:+.0f} ms;",
              f"- once per run: `ray.init` of a local cluster {ov['ray_init_s']:.1f} s, one worker's start "
              f"(process, model, onnxruntime sessions) {ov['worker_start_s']:.1f} s.", "",
              "## Projection", "",
              f"T(N) = start + E / (N r1 eff): r1 = {pr['r1_estimates_per_s']:.2f} estimates/s for one Ray worker (one core), "
              f"eff = {pr['efficiency_at_2']:.2f} (2 workers' throughput / twice one's, measured here), start = "
              f"{pr['start_s']:.0f} s (cluster and workers). It assumes the efficiency measured at 2 workers holds at N, "
              "every node reads the dataset from a shared file system without becoming the bottleneck, and estimates cost "
              "what these do; real data's cost per estimate varies (0.1-1.5 s: more when the refiner's rescue stages run).", "",
              "| job | estimates | cores | projected time | estimates/s |", "|---|---|---|---|---|"]
    for j in pr["jobs"]:
        t = f"{j['hours']:.2f} h" if j["hours"] >= 1 else f"{j['minutes']:.1f} min"
        lines.append(f"| {j['job']} | {j['estimates']:,} | {j['cores']} | {t} | {j['estimates_per_s']:.1f} |")
    lines += ["", "For reference, one local process: " + "; ".join(
        f"{j['estimates']:,} estimates {j['hours']:.2f} h" for j in pr["jobs_local_one_process"]) + ".", ""]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m scflow2_training.bench.scale_out", description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--images", type=int, default=200, help="images of the written dataset")
    p.add_argument("--objects", type=int, default=8, help="novel meshes in the dataset")
    p.add_argument("--hypotheses", type=int, default=2, help="estimates per instance")
    p.add_argument("--seed", type=int, default=1, help="dataset seed")
    p.add_argument("--data", type=Path, default=None, help="dataset folder (default: a temporary one)")
    p.add_argument("--out", type=Path, required=True, help="report folder")
    args = p.parse_args(argv)
    command = "python -m scflow2_training.bench.scale_out " + " ".join(
        a for a in (argv if argv is not None else sys.argv[1:]) if a)
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data or Path(tmp) / "synth"
        results = _dataset(data, args.images, args.objects, args.hypotheses, args.seed)
        res = measure(data, results, Path(tmp) / "runs")
    res["command"] = command
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "scale_out.json").write_text(json.dumps(res, indent=1))
    (args.out / "README.md").write_text(report(res, command))
    print(report(res, command))
    return 0


if __name__ == "__main__":
    sys.exit(main())
