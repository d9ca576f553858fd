"""Depth polish (refine/polish.py) and pose score (refine/score.py) on synthetic RGB-D frames:
timing, accuracy against the number of steps and the score's ranking rate; the frames are shared
with tests/test_polish_score.py.

    nice -n 15 python -m scflow2_training.bench.polish              # default config, ~1 min
    nice -n 15 python -m scflow2_training.bench.polish --variants   # + the alternatives, ~4 min

Frames: the object (asymmetric: box + bump, L-shape, bumpy blob) at ~0.6 m in front of a
background plane, rendered at 640 x 480 with exact depth (optionally 1 mm Gaussian noise and
a box occluder in front of ~30 % of the object); the 128 x 128 crop is built with
crop_box_from_pose at the *initial* pose, exactly as the refiner does.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np
import trimesh

from scflow2.geometry import make_pose, perturb_pose, random_rotation, se3_act
from scflow2.refine.crop import crop_box_from_pose, warp_depth
from scflow2.refine.polish import PolishConfig, polish_pose
from scflow2.refine.score import pose_score
from scflow2.render import PreparedMesh, render_scene

K_VGA = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])
SIZE = (480, 640)
CROP = 128


def _box_bump() -> PreparedMesh:
    """10 x 6 x 4 cm box with a 3 x 2.5 x 2 cm block and a 1.5 cm sphere bump off-centre."""
    body = trimesh.creation.box(extents=(0.10, 0.06, 0.04))
    block = trimesh.creation.box(extents=(0.03, 0.025, 0.02))
    block.apply_translation((0.025, 0.012, 0.03))
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.015)
    ball.apply_translation((-0.03, -0.02, 0.015))
    return PreparedMesh(trimesh.util.concatenate([body, block, ball]), name="box_bump")


def _l_shape() -> PreparedMesh:
    a = trimesh.creation.box(extents=(0.12, 0.03, 0.03))
    b = trimesh.creation.box(extents=(0.03, 0.08, 0.03))
    b.apply_translation((0.045, 0.055, 0.0))
    c = trimesh.creation.cylinder(radius=0.012, height=0.05, sections=24)
    c.apply_translation((-0.04, 0.0, 0.035))
    return PreparedMesh(trimesh.util.concatenate([a, b, c]), name="l_shape")


def _bumpy() -> PreparedMesh:
    """Asymmetric blob, 5120 faces, ~12 cm across (as tests/conftest.py)."""
    m = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    v = m.vertices
    v = v * (1 + 0.25 * np.sin(7 * v[:, :1] / 0.05) * np.cos(5 * v[:, 1:2] / 0.05)) * [1.2, 0.9, 0.7]
    return PreparedMesh(trimesh.Trimesh(v, m.faces, process=False), name="bumpy")


_MESHES: dict[str, PreparedMesh] = {}


def mesh(name: str) -> PreparedMesh:
    if name not in _MESHES:
        _MESHES[name] = {"box_bump": _box_bump, "l_shape": _l_shape, "bumpy": _bumpy}[name]()
    return _MESHES[name]


_PLANE = PreparedMesh(trimesh.creation.box(extents=(0.32, 0.32, 0.01)), name="plane")  # covers every crop
_OCCLUDER = PreparedMesh(trimesh.creation.box(extents=(0.2, 0.3, 0.01)), name="occluder")


@dataclass
class Frame:
    mesh: PreparedMesh
    T_gt: np.ndarray
    depth: np.ndarray  # (H, W) float32 metres
    occluded_fraction: float


def make_frame(m: PreparedMesh, rng: np.random.Generator, noise_m: float = 0.0, occlude: float = 0.0,
               z: float = 0.6, background: bool = True) -> Frame:
    """GT pose at ~z m, background plane 12 cm behind the object centre (background=False: no
    depth around the object, as against a dark or out-of-range background), optional occluder
    covering about `occlude` of the object's pixels (from the left), Gaussian depth noise."""
    T_gt = make_pose(random_rotation(rng), [rng.uniform(-0.05, 0.05), rng.uniform(-0.04, 0.04), z])
    items = [(m, T_gt)] + ([(_PLANE, make_pose(np.eye(3), [T_gt[0, 3], T_gt[1, 3], z + 0.12]))] if background else [])
    frac = 0.0
    if occlude > 0:
        alone = render_scene(items[:1], K_VGA, SIZE)
        cols = np.nonzero(alone.mask)[1]
        u_edge = np.quantile(cols, occlude)
        z_front = T_gt[2, 3] - 0.12
        x_right = (u_edge - K_VGA[0, 2]) * z_front / K_VGA[0, 0]
        items.append((_OCCLUDER, make_pose(np.eye(3), [x_right - 0.1, T_gt[1, 3], z_front + 0.005])))
        scene = render_scene(items, K_VGA, SIZE)
        frac = 1.0 - float((scene.instance == 0).sum()) / float(alone.mask.sum())
    else:
        scene = render_scene(items, K_VGA, SIZE)
    depth = scene.depth.astype(np.float64)
    if noise_m > 0:
        depth = np.where(depth > 0, depth + rng.normal(0, noise_m, depth.shape), 0.0)
    return Frame(m, T_gt, depth.astype(np.float32), frac)


def crop_for(frame: Frame, T_init: np.ndarray):
    """The refiner's crop: box from the initial pose -> (K_crop, depth_crop)."""
    box = crop_box_from_pose(frame.mesh, K_VGA, T_init, 1.1, CROP)
    return box.K_crop(K_VGA), warp_depth(frame.depth, box)


def add_m(m: PreparedMesh, T_est: np.ndarray, T_gt: np.ndarray) -> float:
    return float(np.linalg.norm(se3_act(T_est, m.vertices) - se3_act(T_gt, m.vertices), axis=1).mean())


def ranking_cases(n_per_shape: int, seed: int, noise_m: float = 0.001, occlude_every: int = 3,
                  angle_deg: float = 5.0, shift_m: float = 0.005, background: bool = True):
    """(mesh, T_gt, T_perturbed, K_crop, depth_crop) with the crop from the perturbed pose."""
    rng = np.random.default_rng(seed)
    for name in ("box_bump", "bumpy", "l_shape"):
        for i in range(n_per_shape):
            fr = make_frame(mesh(name), rng, noise_m=noise_m, background=background,
                            occlude=0.3 if occlude_every and i % occlude_every == occlude_every - 1 else 0.0)
            Tp = perturb_pose(fr.T_gt, angle_deg, shift_m, rng)
            K_crop, depth_crop = crop_for(fr, Tp)
            yield fr.mesh, fr.T_gt, Tp, K_crop, depth_crop


def run(with_variants: bool) -> None:
    """Prints timing (wall and process CPU time), accuracy vs steps and the score's ranking rate.
    with_variants: also the alternatives the defaults were chosen over."""
    m = mesh("bumpy")
    print(f"mesh 'bumpy': {len(m.faces)} faces, diameter {m.diameter * 1000:.0f} mm; crop {CROP}")
    cfg = PolishConfig()
    for start in ((3.0, 0.003), (10.0, 0.010)):
        rng = np.random.default_rng(100)
        frames = [make_frame(m, rng, noise_m=0.001) for _ in range(30)]
        inits = [perturb_pose(f.T_gt, start[0], start[1], rng) for f in frames]
        crops = [crop_for(f, T0) for f, T0 in zip(frames, inits)]
        polish_pose(m, crops[0][0], inits[0], crops[0][1], cfg)  # warm-up (BVH build)
        wall, cpu, sc_wall, sc_cpu, runs = [], [], [], [], []
        for T0, (K_crop, d) in zip(inits, crops):
            w0, c0 = time.perf_counter(), time.process_time()
            r = polish_pose(m, K_crop, T0, d, cfg)
            wall.append(time.perf_counter() - w0)
            cpu.append(time.process_time() - c0)
            runs.append((r.steps_run, r.renders))
            w0, c0 = time.perf_counter(), time.process_time()
            pose_score(m, K_crop, r.pose, d)
            sc_wall.append(time.perf_counter() - w0)
            sc_cpu.append(time.process_time() - c0)
        sr, rr = np.mean(runs, 0)
        print(f"polish default (steps {cfg.steps}), start {start[0]:.0f} deg / {start[1] * 1e3:.0f} mm, 1 mm noise, 30 poses:"
              f" wall median {np.median(wall) * 1e3:.2f} ms (p90 {np.quantile(wall, 0.9) * 1e3:.2f}),"
              f" CPU median {np.median(cpu) * 1e3:.2f} ms; mean steps run {sr:.1f}, renders {rr:.1f};"
              f" pose_score wall {np.median(sc_wall) * 1e3:.2f} ms, CPU {np.median(sc_cpu) * 1e3:.2f} ms")

    variants = {"default": cfg}
    if with_variants:
        variants.update({
            "render_stride1": replace(cfg, render_stride=1),
            "huber": replace(cfg, kernel="huber"),
            "search_px1": replace(cfg, search_px=1),
            "never_rerender": replace(cfg, max_renders=1),
            "max_renders4": replace(cfg, max_renders=4),
            "old_gates": replace(cfg, gate_start_m=0.02, gate_shrink=0.5),
        })
    for start in ((3.0, 0.003), (10.0, 0.010)):
        for occl in (0.0, 0.3):
            rng = np.random.default_rng(200)
            cases = []
            for name in ("box_bump", "bumpy", "l_shape"):
                for _ in range(20):
                    fr = make_frame(mesh(name), rng, noise_m=0.001, occlude=occl)
                    T0 = perturb_pose(fr.T_gt, start[0], start[1], rng)
                    cases.append((fr, T0, crop_for(fr, T0)))
            base = np.median([add_m(fr.mesh, T0, fr.T_gt) for fr, T0, _ in cases])
            print(f"start {start[0]:.0f} deg / {start[1] * 1000:.0f} mm, occluder {occl:.0%}, 1 mm noise,"
                  f" {len(cases)} cases (3 shapes): initial median ADD {base * 1000:.2f} mm;"
                  " per steps: median / p90 ADD mm, median CPU ms")
            for vname, vcfg in variants.items():
                row = []
                for steps in (1, 2, 3, 4, 5, 6, 8, 10):
                    c = replace(vcfg, steps=steps)
                    adds, ts = [], []
                    for fr, T0, (K_crop, d) in cases:
                        c0 = time.process_time()
                        res = polish_pose(fr.mesh, K_crop, T0, d, c)
                        ts.append(time.process_time() - c0)
                        adds.append(add_m(fr.mesh, res.pose, fr.T_gt))
                    row.append(f"{steps}: {np.median(adds) * 1e3:.2f}/{np.quantile(adds, 0.9) * 1e3:.2f} {np.median(ts) * 1e3:.1f}")
                print(f"  {vname:>15}  " + " | ".join(row), flush=True)

    for ang, shift in ((5.0, 0.005), (2.0, 0.002)):
        wins, n, margins = 0, 0, []
        rng_seed = 300 if ang == 5.0 else 301
        for m_, T_gt, Tp, K_crop, d in ranking_cases(20, seed=rng_seed, angle_deg=ang, shift_m=shift):
            a, b = pose_score(m_, K_crop, T_gt, d).score, pose_score(m_, K_crop, Tp, d).score
            wins += a > b
            margins.append(a - b)
            n += 1
        print(f"score ranking GT vs {ang:.0f} deg / {shift * 1e3:.0f} mm (1 mm noise, 1/3 with 30 % occluder): {wins}/{n}"
              f" = {wins / n:.1%}, median margin {np.median(margins):.3f}, min margin {np.min(margins):.3f}")


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m scflow2_training.bench.polish", description=__doc__.split("\n")[0])
    p.add_argument("--variants", action="store_true", help="also the alternatives the defaults were chosen over")
    run(p.parse_args(argv).variants)


if __name__ == "__main__":
    main()
