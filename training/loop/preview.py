"""Preview of the synthetic training data: a contact sheet and the data-engine throughput.

    python -m scflow2_training.loop.preview --out DIR [--n 6] [--seed 0] [--start 0]
                                       [--throughput-samples 30] [--throughput-workers 2]

Writes DIR/contact_sheet.png, one row per sample of SyntheticPoseDataset over a procedural
zoo (train split), columns:

    real (masked)   the real crop RGB as the network sees it (masked by the dilated render mask)
    real (raw)      the same crop before masking (the synthetic sensor image)
    ref @ T0        the reference render at the initial pose
    masks           red = render mask at T0, green = GT visible mask of the object (yellow = both)
    grid valid      1/8 grid (nearest upsampled): dark grey = grid render mask at T0,
                    white = GT flow valid (visible at the GT pose)
    flow HSV        GT flow on the grid, hue = direction, value = magnitude (row max in label)
    flow arrows     GT flow (x 8, crop pixels) from each valid grid cell centre, over the raw crop:
                    arrow heads land where the surface point sits at the GT pose
    real depth      raw sensor depth of the crop (turbo, row-shared range, 0 = black); white
                    outline = the dilated render mask, inside which the network sees it
    ren depth       rendered depth at T0 (same range)
    label           mesh, occlusion, initial errors (T0 vs T_gt), noise scale, counts

Throughput is printed to stdout: single process (samples/s with the time split over the
stages of `sample.make_sample`, timed through its lap hook; the staged sample is checked equal
to the dataset's output), and, with --throughput-workers N, through a
torch DataLoader with N worker processes, batch 8, over ~200 samples after warm-up.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import torch

from scflow2.geometry.se3 import rotation_angle_deg
from scflow2.refine.inputs import DILATE_FRAC

from ..data.dataset import Curriculum, SyntheticPoseDataset
from ..data.meshes import procedural_zoo, split_zoo

STAGES = ("mesh+distractor", "camera+jitter+box", "appearance", "render_observation", "reference render",
          "grid render", "crop_inputs", "flow+validity", "to torch")
COLUMNS = ("real (masked)", "real (raw)", "ref @ T0", "masks T0/GT", "grid valid", "flow HSV",
           "flow arrows", "real depth", "ren depth")


# ---------------------------------------------------------------- staged sample


def staged_sample(ds: SyntheticPoseDataset, i: int) -> tuple[dict[str, np.ndarray], dict, dict[str, float]]:
    """ds[i] with each stage timed (`SyntheticPoseDataset.sample_arrays` with a lap hook and its
    intermediates) -> (sample dict of numpy arrays, extras, seconds per stage).

    extras: mesh name, noise_scale, the unmasked real crop, the GT visible mask, the clean
    depth, K_crop, rho. The caller may compare the sample with ds[i] (see `check_staged`)."""
    tm: dict[str, float] = {}
    t = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal t
        now = time.perf_counter()
        tm[name] = tm.get(name, 0.0) + now - t
        t = now

    parts: dict = {}
    sample = ds.sample_arrays(i, lap=lap, parts=parts)
    {k: torch.from_numpy(np.asarray(v)) for k, v in sample.items()}  # the dataset's last step, timed
    lap("to torch")
    obs = parts["obs"]
    extras = {
        "mesh": parts["mesh"].name, "noise_scale": parts["cfg"].noise_scale, "rgb_raw": obs.rgb, "visible": obs.visible,
        "clean_depth": obs.clean_depth, "ren_depth": parts["ref"].depth, "K_crop": parts["K_crop"], "rho": parts["rho"],
        "n_distractors": parts["n_distractors"], "sensor_depth": obs.depth,
    }
    return sample, extras, tm


def check_staged(ds: SyntheticPoseDataset, i: int, sample: dict[str, np.ndarray]) -> list[str]:
    """Keys where the staged sample differs from ds[i] (empty: the replica is exact)."""
    ref = ds[i]
    return [k for k in ref if not np.array_equal(ref[k].numpy(), np.asarray(sample[k]))]


# ---------------------------------------------------------------- drawing


def pose_errors(T0: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """-> (rotation error deg, translation error mm) of T0 against T_gt."""
    T0, T_gt = np.asarray(T0, np.float64), np.asarray(T_gt, np.float64)
    r = float(rotation_angle_deg(T0[:3, :3] @ T_gt[:3, :3].T))
    return r, float(np.linalg.norm(T0[:3, 3] - T_gt[:3, 3]) * 1000)


def _up(img: np.ndarray, tile: int) -> np.ndarray:
    return cv2.resize(img, (tile, tile), interpolation=cv2.INTER_NEAREST)


def _rgb_u8(chw_or_hwc: np.ndarray) -> np.ndarray:
    a = np.asarray(chw_or_hwc)
    if a.ndim == 3 and a.shape[0] == 3:
        a = a.transpose(1, 2, 0)
    if a.dtype != np.uint8:
        a = (np.clip(a, 0, 1) * 255).round().astype(np.uint8)
    return np.ascontiguousarray(a)


def depth_color(depth: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) RGB uint8, turbo over [lo, hi], 0 (invalid) = black."""
    d = np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1)
    col = cv2.applyColorMap((d * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
    return np.where((depth > 0)[..., None], col, 0).astype(np.uint8)


def flow_hsv(flow_chw: np.ndarray, valid: np.ndarray, max_mag: float) -> np.ndarray:
    """(2, g, g) flow -> (g, g, 3) RGB: hue = direction, value = |flow| / max_mag; black = invalid."""
    u, v = flow_chw[0], flow_chw[1]
    mag = np.hypot(u, v)
    hue = ((np.degrees(np.arctan2(v, u)) % 360) / 2).astype(np.uint8)
    val = np.clip(mag / max(max_mag, 1e-6), 0, 1) * 255
    hsv = np.stack([hue, np.full_like(hue, 255), val.astype(np.uint8)], -1)
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    return np.where(valid[..., None], rgb, 0).astype(np.uint8)


def mask_overlay(ren_mask: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """red = render mask at T0, green = GT visible mask, yellow = both."""
    out = np.zeros((*ren_mask.shape, 3), np.uint8)
    out[..., 0] = ren_mask * 255
    out[..., 1] = visible * 255
    return out


def flow_arrows(rgb_raw: np.ndarray, flow_chw: np.ndarray, valid: np.ndarray, grid_mask: np.ndarray,
                stride: int, tile: int) -> np.ndarray:
    """GT flow as arrows over the raw crop, in crop pixels: from cell centre stride*j + (stride-1)/2."""
    s = rgb_raw.shape[0]
    scale = tile / s
    img = _up(_rgb_u8(rgb_raw), tile)
    img = (img * 0.6).astype(np.uint8)
    g = valid.shape[0]
    for i in range(g):
        for j in range(g):
            if not grid_mask[i, j]:
                continue
            x0, y0 = stride * j + (stride - 1) / 2, stride * i + (stride - 1) / 2
            x1, y1 = x0 + stride * flow_chw[0, i, j], y0 + stride * flow_chw[1, i, j]
            p0 = (int(round((x0 + 0.5) * scale - 0.5)), int(round((y0 + 0.5) * scale - 0.5)))
            p1 = (int(round((x1 + 0.5) * scale - 0.5)), int(round((y1 + 0.5) * scale - 0.5)))
            colour = (60, 255, 60) if valid[i, j] else (255, 60, 60)
            cv2.arrowedLine(img, p0, p1, colour, 1, cv2.LINE_AA, tipLength=0.25)
    return img


def _text_panel(lines: Sequence[str], height: int, width: int) -> np.ndarray:
    img = np.full((height, width, 3), 24, np.uint8)
    fs = max(0.4, height / 480)
    step = int(15 * fs / 0.4)
    for k, line in enumerate(lines):
        cv2.putText(img, line, (6, 14 + k * step), cv2.FONT_HERSHEY_SIMPLEX, fs, (235, 235, 235), 1, cv2.LINE_AA)
    return img


def sample_row(sample: dict[str, np.ndarray], extras: dict, tile: int, stride: int) -> tuple[np.ndarray, list[str]]:
    """One contact-sheet row (RGB uint8) and its label lines."""
    S = sample["ren_mask"].shape[-1]
    ren_mask = sample["ren_mask"][0] > 0
    keep = _keep(ren_mask)
    real_d = extras["sensor_depth"]
    ren_d = np.where(ren_mask, extras["ren_depth"], 0.0)
    both = np.concatenate([real_d[real_d > 0], ren_d[ren_d > 0]])
    lo, hi = (np.percentile(both, 2), np.percentile(both, 98)) if both.size else (0.0, 1.0)
    lo, hi = lo - 0.01, hi + 0.01
    valid = sample["gt_flow_valid"] > 0
    gmask = sample["grid_mask"] > 0
    flow = sample["gt_flow"]
    mags = np.hypot(flow[0], flow[1])[gmask]
    fmax = float(mags.max()) if mags.size else 0.0
    gv = np.zeros((*gmask.shape, 3), np.uint8)
    gv[gmask] = 90
    gv[valid] = 255
    tiles = [
        _up(_rgb_u8(sample["real_rgb"]), tile),
        _up(_rgb_u8(extras["rgb_raw"]), tile),
        _up(_rgb_u8(sample["ren_rgb"]), tile),
        _up(mask_overlay(ren_mask, extras["visible"]), tile),
        _up(gv, tile),
        _up(flow_hsv(flow, valid, fmax), tile),
        flow_arrows(extras["rgb_raw"], flow, valid, gmask, stride, tile),
        _outline(_up(depth_color(real_d, lo, hi), tile), _up(keep.astype(np.uint8), tile)),
        _up(depth_color(ren_d, lo, hi), tile),
    ]
    for t in tiles:  # thin separators
        t[:, -1] = 255
        t[-1, :] = 255
    r, tr = pose_errors(sample["T0"], sample["T_gt"])
    seen = keep & extras["visible"]
    holes = float(((sample["real_xyz"][3] == 0) & seen).sum() / max(seen.sum(), 1))
    my, mx = np.nonzero(ren_mask)
    off = (np.nan, np.nan)
    if my.size:
        off = (0.5 * (mx.min() + mx.max()) - (S - 1) / 2, 0.5 * (my.min() + my.max()) - (S - 1) / 2)
    lines = [
        extras["mesh"],
        f"diam {sample['diameter'] * 1000:.0f} mm  z {sample['T_gt'][2, 3]:.2f} m",
        f"occlusion {sample['occlusion'] * 100:.0f} %",
        f"init err {r:.1f} deg  {tr:.0f} mm",
        f"noise scale {extras['noise_scale']:.2f}  rho {extras['rho']:.2f}",
        f"grid mask {int(gmask.sum())}  valid {int(valid.sum())}",
        f"flow max {fmax:.2f} cells ({fmax * stride:.0f} px)",
        f"ren-mask centre off {off[0]:+.1f},{off[1]:+.1f} px",
        f"holes on visible obj {holes * 100:.0f} %",
        f"depth {lo:.2f}-{hi:.2f} m  distr {extras['n_distractors']}",
    ]
    return np.concatenate(tiles, 1), lines


def _outline(img: np.ndarray, mask_u8: np.ndarray) -> np.ndarray:
    """Draw the boundary of mask_u8 in white on img (the network's input region)."""
    contours, _ = cv2.findContours(mask_u8, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(img, contours, -1, (255, 255, 255), 1)
    return img


def _keep(ren_mask: np.ndarray) -> np.ndarray:
    from scflow2.refine.crop import dilate_mask

    return dilate_mask(ren_mask, int(round(DILATE_FRAC * ren_mask.shape[0])))


def contact_sheet(rows: list[tuple[np.ndarray, list[str]]], tile: int) -> np.ndarray:
    """Rows (+ their labels) -> the sheet (RGB uint8) with a header of column names."""
    label_w = int(tile * 1.6)
    header = np.full((28, rows[0][0].shape[1] + label_w, 3), 40, np.uint8)
    for c, name in enumerate(COLUMNS):
        cv2.putText(header, name, (c * tile + 4, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(header, "label", (len(COLUMNS) * tile + 4, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                cv2.LINE_AA)
    body = [np.concatenate([img, _text_panel(lines, img.shape[0], label_w)], 1) for img, lines in rows]
    return np.concatenate([header, *body], 0)


# ---------------------------------------------------------------- throughput


def throughput_single(ds: SyntheticPoseDataset, indices: Sequence[int]) -> tuple[float, dict[str, float], float]:
    """-> (samples/s of ds[i], mean seconds per stage of the staged replica, samples/s staged)."""
    t = time.perf_counter()
    for i in indices:
        ds[i]
    rate = len(indices) / (time.perf_counter() - t)
    acc: dict[str, float] = defaultdict(float)
    t = time.perf_counter()
    for i in indices:
        for k, v in staged_sample(ds, i)[2].items():
            acc[k] += v
    staged_rate = len(indices) / (time.perf_counter() - t)
    return rate, {k: acc[k] / len(indices) for k in STAGES}, staged_rate


def warm_mesh_cache(ds: SyntheticPoseDataset) -> float:
    """Build every mesh of ds with its lazy parts (BVH, diameter, crop points) -> seconds.
    A one-off per process: each DataLoader worker pays it once."""
    t = time.perf_counter()
    for k in range(len(ds.entries)):
        pm, _ = ds._mesh(k)
        pm.embree, pm.diameter, pm.sample_points, pm.bbox_corners  # noqa: B018 (cached properties)
    return time.perf_counter() - t


def _warm_worker(_worker_id: int) -> None:
    ds = torch.utils.data.get_worker_info().dataset
    warm_mesh_cache(ds.dataset if isinstance(ds, torch.utils.data.Subset) else ds)


def throughput_loader(ds: SyntheticPoseDataset, workers: int, batch: int = 8, n: int = 200,
                      offset: int = 10_000) -> tuple[float, float]:
    """samples/s through a DataLoader (workers, batch) over ~n samples after warm-up (mesh caches
    built in worker_init_fn, the first 2 batches per worker not timed) -> (samples/s, startup s)."""
    n_batches = -(-n // batch)
    warm = 2 * max(workers, 1)
    sub = torch.utils.data.Subset(ds, range(offset, offset + (warm + n_batches) * batch))
    t0 = time.perf_counter()
    loader = torch.utils.data.DataLoader(sub, batch_size=batch, num_workers=workers, shuffle=False,
                                         worker_init_fn=_warm_worker if workers > 0 else None)
    it = iter(loader)
    for _ in range(warm):
        next(it)
    startup = time.perf_counter() - t0
    t = time.perf_counter()
    count = 0
    for b in it:
        count += len(b["T0"])
    return count / (time.perf_counter() - t), startup


# ---------------------------------------------------------------- CLI


def build_dataset(seed: int, zoo_size: int, start: int) -> SyntheticPoseDataset:
    train, _val = split_zoo(procedural_zoo(zoo_size, seed=seed))
    return SyntheticPoseDataset(train, seed=seed, curriculum=Curriculum(), start=start)


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m scflow2_training.loop.preview", description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, required=True, help="output folder (contact_sheet.png)")
    p.add_argument("--n", type=int, default=6, help="samples (rows) in the sheet")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--start", type=int, default=0,
                   help="dataset start index (curriculum: 0 = easy start, >= 60000 = full noise)")
    p.add_argument("--zoo-size", type=int, default=24, help="procedural meshes (train split is used)")
    p.add_argument("--tile", type=int, default=160, help="tile side in the sheet (pixels)")
    p.add_argument("--throughput-samples", type=int, default=30, help="single-process samples (0 = skip)")
    p.add_argument("--throughput-workers", type=int, default=0,
                   help="also measure a DataLoader with this many workers, batch 8, ~200 samples")
    args = p.parse_args(argv)

    ds = build_dataset(args.seed, args.zoo_size, args.start)
    args.out.mkdir(parents=True, exist_ok=True)
    rows, mismatches = [], []
    stride = ds.cfg.stride
    for i in range(args.n):
        sample, extras, _ = staged_sample(ds, i)
        mismatches += [f"{i}:{k}" for k in check_staged(ds, i, sample)]
        rows.append(sample_row(sample, extras, args.tile, stride))
        r, t = pose_errors(sample["T0"], sample["T_gt"])
        print(f"sample {i}: {extras['mesh']:<28} occlusion {sample['occlusion'] * 100:5.1f} %  "
              f"init {r:5.1f} deg {t:6.1f} mm  valid {int(sample['gt_flow_valid'].sum()):3d}/"
              f"{int(sample['grid_mask'].sum()):3d}")
    sheet = contact_sheet(rows, args.tile)
    path = args.out / "contact_sheet.png"
    cv2.imwrite(str(path), sheet[..., ::-1])
    print(f"wrote {path} ({sheet.shape[1]} x {sheet.shape[0]})")
    print("staged replica equals the dataset: " + ("yes" if not mismatches else f"NO ({', '.join(mismatches)})"))

    if args.throughput_samples > 0:
        idx = range(1000, 1000 + args.throughput_samples)
        cold = warm_mesh_cache(ds)
        print(f"mesh cache: {len(ds.entries)} meshes built (+ BVH, diameter) in {cold:.2f} s, once per process")
        rate, stages, staged_rate = throughput_single(ds, idx)
        print(f"single process: {rate:.1f} samples/s ({1000 / rate:.1f} ms/sample) over {len(idx)} samples, "
              f"mesh cache warm")
        total = sum(stages.values())
        print(f"breakdown (staged replica, {staged_rate:.1f} samples/s):")
        for k in STAGES:
            print(f"  {k:<20} {stages[k] * 1000:7.2f} ms  {100 * stages[k] / total:5.1f} %")
    if args.throughput_workers > 0:
        rate, startup = throughput_loader(ds, args.throughput_workers)
        print(f"DataLoader {args.throughput_workers} workers, batch 8: {rate:.1f} samples/s over ~200 samples "
              f"after warm-up (startup + mesh builds + first batches {startup:.1f} s)")


if __name__ == "__main__":
    main()
