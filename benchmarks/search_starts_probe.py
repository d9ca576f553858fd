"""Probe (not part of the refiner): a translation search for the small objects the
refiner still misses. The initial pose moved on a 5 x 5 x 5 grid (+-0.6 diameters along the
camera's x and y, +-15 % of the distance along z), each scored by score.pose_score (stride 4) in
a crop 2.2 x the object's projected size; the 3 best are then refined in full (refine() from
each, its own guard and rescue included). Prints ADD / d (ADD-S for symmetric meshes) of each
start and result, with the ground truth's score in that crop.

    python benchmarks/search_starts_probe.py SEED N INSTANCES   # e.g. 3 64 5,13,55,58
"""
import sys, numpy as np, time
from pathlib import Path
from scflow2 import PoseRefiner
from scflow2.metrics import add as add_m, adds
from scflow2.geometry.se3 import make_pose
from scflow2.refine.score import pose_score
from scflow2.refine.crop import crop_box_from_pose, warp_depth
from scflow2_training.bench.frames import make_frames, paper_jitter_pose, zoo_sources
seed, n = int(sys.argv[1]), int(sys.argv[2]); only = [int(x) for x in sys.argv[3].split(",")]
frames = make_frames(zoo_sources(registry_cache=Path("cache/meshes")), n, seed=seed, progress=False)
ref = PoseRefiner.from_onnx("sdk/scflow2/models/default")
def err(f, T):  # ADD / d (ADD-S for symmetric meshes)
    e = adds(f.points, T, f.T_gt) if len(f.symmetries) > 1 else add_m(f.points, T, f.T_gt)
    return e / f.diameter
for f in frames:
    if f.index not in only: continue
    T0 = paper_jitter_pose(f, seed)
    pm, c = ref.prepare_mesh(f.mesh).centred
    C = make_pose(np.eye(3), c); P0 = T0 @ C
    box = crop_box_from_pose(pm, f.K, P0, 2.2, 128)
    Kc = box.K_crop(f.K); dc = warp_depth(f.depth, box)
    t0 = time.perf_counter()
    cands = []
    d = pm.diameter; z0 = P0[2, 3]
    for dz in (-0.15 * z0, -0.075 * z0, 0.0, 0.075 * z0, 0.15 * z0):
        for dx in np.linspace(-0.6, 0.6, 5) * d:
            for dy in np.linspace(-0.6, 0.6, 5) * d:
                P = P0.copy(); P[:3, 3] += [dx, dy, dz]
                cands.append((pose_score(pm, Kc, P, dc, stride=4).score, P))
    dt = time.perf_counter() - t0
    cands.sort(key=lambda x: -x[0])
    s_gt = pose_score(pm, Kc, f.T_gt @ C, dc, stride=4).score
    top = cands[:3]
    outs = []
    for sc, P in top:
        T1 = P @ np.linalg.inv(C)
        r = ref.refine(f.rgb, f.depth, f.K, f.mesh, T1)
        outs.append(f"start {err(f,T1):.2f} (s {sc:.2f}) -> {err(f, r.pose):.2f} ({r.score:.2f})")
    print(f.index, f"d={f.diameter*1e3:.0f} init {err(f,T0):.2f} gt_s {s_gt:.2f} search {dt*1e3:.0f} ms |", " | ".join(outs), flush=True)
