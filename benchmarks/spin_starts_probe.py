"""Probe (not part of the refiner): for paper-jitter frames whose refined pose misses
ADD < 0.1 d, refine again from that pose turned -60 / -30 / +30 / +60 deg about the mesh's
principal axis (the eigenvector of the point covariance whose eigenvalue stands apart) and print
each result's ADD / d and score, next to the returned pose's and the ground truth's score.

    python benchmarks/spin_starts_probe.py SEED N [INSTANCES]   # e.g. 4 128 (all misses)
"""
import sys, numpy as np
from pathlib import Path
from scflow2 import PoseRefiner
from scflow2.metrics import add as add_m
from scflow2.geometry.se3 import make_pose, so3_exp
from scflow2.refine.score import pose_score
from scflow2_training.bench.frames import make_frames, paper_jitter_pose, zoo_sources
seed, n = int(sys.argv[1]), int(sys.argv[2]); only = [int(x) for x in sys.argv[3].split(",")] if len(sys.argv) > 3 else None
frames = make_frames(zoo_sources(registry_cache=Path("cache/meshes")), n, seed=seed, progress=False)
ref = PoseRefiner.from_onnx("sdk/scflow2/models/default")
def add(f, T):  # ADD / d
    e = add_m(f.points, T, f.T_gt)
    return e / f.diameter
for f in frames:
    if only and f.index not in only: continue
    T0 = paper_jitter_pose(f, seed)
    r = ref.refine(f.rgb, f.depth, f.K, f.mesh, T0)
    if add(f, r.pose) < 0.1: continue
    pm, cc = ref.prepare_mesh(f.mesh).centred
    C = make_pose(np.eye(3), cc)
    p = ref._prepare(f.rgb, f.depth, f.K, pm, T0 @ C)
    s_gt = pose_score(pm, p.K_crop, f.T_gt @ C, p.depth_crop, stride=2).score
    pts = f.points - f.points.mean(0)
    w, V = np.linalg.eigh(pts.T @ pts / len(pts))
    gaps = [abs(w[1]-w[0])/w[1], abs(w[2]-w[1])/w[2]]
    axis = V[:, 2] if gaps[0] < gaps[1] else V[:, 0]
    c = f.points.mean(0)
    out = [f"truth score {s_gt:.2f}; returned {add(f, r.pose):.2f} ({r.score:.2f})"]
    for ang in (-60, -30, 30, 60):
        Rz = so3_exp(axis * np.deg2rad(ang))
        S = make_pose(Rz, c - Rz @ c)  # rotation about the axis through the centroid (object frame)
        T1 = r.pose @ S
        r1 = ref.refine(f.rgb, f.depth, f.K, f.mesh, T1)
        out.append(f"{ang:+d}: start {add(f,T1):.2f} -> {add(f, r1.pose):.2f} ({r1.score:.2f})")
    print(f.index, f"gap={min(gaps):.2f}", " | ".join(out), flush=True)
