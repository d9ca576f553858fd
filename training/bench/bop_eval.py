"""A BOP results file before / after scflow2 refinement: BOP19 evaluation (VSD, MSSD, MSPD
recall with the toolkit's greedy matching, ADD(-S)) of the estimates on the images they cover,
the refinement of the file (`scflow2.refine_bop`), the reports, and the command line (`main_bop`).

Conventions: metres inside (BOP files in mm), T_cam_obj (4, 4), OpenCV K; AR in [0, 1].
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from collections import defaultdict
from contextlib import nullcontext
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Sequence

import numpy as np

from scflow2.bop import BopDataset, BopEstimate, read_results_csv
from scflow2.geometry.se3 import nearest_rotation
from scflow2.metrics import (
    MSPD_REF_WIDTH_PX, MSPD_THETAS_PX, MSSD_THETAS, VSD_TAUS, VSD_THETAS, add, adds, match_greedy, model_symmetries,
    mspd, mssd, rotation_error_deg, sample_model_points, sphere_projections_overlap, translation_error_m, vsd,
)
from scflow2.render import PreparedMesh, render

from .protocol import ADD_THRESHOLD, LMO_NAMES, MIN_VISIB_FRACT, N_MODEL_POINTS
from .report import bop_markdown, command_line, peak_rss_mib, shown_path, software


def _rigid(T: np.ndarray) -> np.ndarray:
    """A pose read from text (BOP GT / CSV, ~8 digits) with its rotation re-orthonormalised
    (the renderer requires R^T R = I within 1e-6)."""
    T = np.array(T, np.float64)
    T[:3, :3] = nearest_rotation(T[:3, :3])
    return T


@dataclass
class BopModels:
    """Per object id: ModelInfo (metres), PreparedMesh, N_MODEL_POINTS uniform surface points
    and the (M, 4, 4) symmetry set of models_info.json."""

    infos: dict
    meshes: dict
    points: dict
    syms: dict


def bop_models(ds: BopDataset, obj_ids: Sequence[int]) -> BopModels:
    """Load the models of obj_ids from a BopDataset (metres)."""
    infos = {o: ds.model_info(o) for o in obj_ids}
    meshes = {o: PreparedMesh(ds.load_mesh(o), name=f"obj_{o:06d}", diameter=infos[o].diameter_m) for o in obj_ids}
    points = {o: sample_model_points(meshes[o].trimesh, N_MODEL_POINTS, seed=0) for o in obj_ids}
    return BopModels(infos, meshes, points, {o: model_symmetries(infos[o]) for o in obj_ids})


def _bop_obj_ids(ds: BopDataset, estimates: Sequence[BopEstimate]) -> list[int]:
    images = {(e.scene_id, e.im_id) for e in estimates}
    return sorted({e.obj_id for e in estimates} | {g.obj_id for s, i in images for g in ds.gt(s, i)})


def _targets(ds: BopDataset, scene: int, im: int) -> list:
    """The GT instances of an image that count as targets (visib_fract >= MIN_VISIB_FRACT when known)."""
    gts, info = ds.gt(scene, im), ds.gt_info(scene, im)
    return [g for k, g in enumerate(gts) if info is None or info[k].get("visib_fract", 1.0) >= MIN_VISIB_FRACT]


def depth_floor(ds: BopDataset, images: Sequence[tuple[int, int]], models: BopModels, model_dir=None) -> dict:
    """How far the frame's own depth puts each target from its GT pose: the depth polish started
    at the GT pose (the refiner with 0 network iterations, no NN-ICP rescue, no selection
    margin: the better-scoring of the GT and its polish), and that pose's ADD against the GT.
    Real datasets' GT and depth disagree by a few mm (calibration, depth registration); no
    depth-based refiner can be scored closer than this. -> {(scene, im, obj): [ADD m per GT
    target of that object, in evaluate_bop's order]}."""
    from scflow2 import PoseRefiner, RefinerConfig, SelectionRule, default_model_dir

    cfg = RefinerConfig(iterations=0, network_below=0.0, register_below=0.0, selection=SelectionRule(margin=0.0, floor=0.0))
    ref = PoseRefiner.from_onnx(model_dir if model_dir is not None else default_model_dir(), config=cfg)
    out: dict[tuple, list[float]] = defaultdict(list)
    for scene, im in sorted(set(images)):
        rgb, depth, K = ds.rgb(scene, im), ds.depth(scene, im), ds.camera(scene, im)
        for g in _targets(ds, scene, im):
            if g.obj_id not in models.meshes:
                continue
            G = _rigid(g.T_cam_obj)
            P = ref.refine(rgb, depth, K, models.meshes[g.obj_id], G).pose
            out[(scene, im, g.obj_id)].append(add(models.points[g.obj_id], P, G))
    return dict(out)


def evaluate_bop(ds: BopDataset, estimates: Sequence[BopEstimate], models: BopModels | None = None) -> dict:
    """BOP19 evaluation of estimates on the images they cover: per image and object, the
    highest-scoring estimates (as many as GT targets) are matched greedily (metrics.match_greedy)
    at every threshold; recall = matches / targets (AR in [0, 1]). Also, per object, the errors
    of the top-scoring estimate against its closest GT instance (by MSSD), in mm / px / deg.
    -> {"targets", "ar", "ar_vsd", "ar_mssd", "ar_mspd", "add_recall", "per_object": {...}}."""
    models = models if models is not None else bop_models(ds, _bop_obj_ids(ds, estimates))
    by_img_obj: dict[tuple, list[BopEstimate]] = defaultdict(list)
    for e in estimates:
        by_img_obj[(e.scene_id, e.im_id, e.obj_id)].append(e)
    tally = _Tally()
    for scene, im in sorted({(e.scene_id, e.im_id) for e in estimates}):
        K, depth = ds.camera(scene, im), ds.depth(scene, im)
        targets = _targets(ds, scene, im)
        for obj in sorted({g.obj_id for g in targets}):
            G = [_rigid(g.T_cam_obj) for g in targets if g.obj_id == obj]
            E = by_img_obj.get((scene, im, obj), [])
            tally.add_targets(obj, len(G), len(E))
            if not E:
                continue
            diam = models.infos[obj].diameter_m
            err, err_vsd = _error_matrices(E, G, models.meshes[obj], models.points[obj], models.syms[obj], diam, K, depth)
            scores = np.array([e.score for e in E])
            tally.add_matches(obj, _match_counts(scores, err, err_vsd, diam, depth.shape[1]))
            tally.per_obj[obj]["top"].append(_top_record(scene, im, scores, err, err_vsd, diam))
    return tally.summary()


def _error_matrices(E: Sequence[BopEstimate], G: Sequence[np.ndarray], mesh: PreparedMesh, pts: np.ndarray,
                    S: np.ndarray, diam: float, K: np.ndarray, depth: np.ndarray) -> tuple[dict, np.ndarray]:
    """Errors of every estimate E against every GT pose G (one object, one image): {"mssd"
    (toolkit shortcut: inf when the translation error >= diameter), "mssd_raw", "mspd", "add",
    "adds", "add_s", "rot", "trans"}: (len(E), len(G)) metres / px / deg, and VSD
    (len(E), len(G), taus) (1 where the poses cannot overlap)."""
    h, w = depth.shape
    gt_depth = [render(mesh, K, T, (h, w)).depth for T in G]
    err = defaultdict(lambda: np.zeros((len(E), len(G))))
    err_vsd = np.ones((len(E), len(G), len(VSD_TAUS)))
    for i, e in enumerate(E):
        T = _rigid(e.T_cam_obj)
        for j, Tg in enumerate(G):
            if T[2, 3] > 0 and sphere_projections_overlap(T, Tg, diam / 2):
                err_vsd[i, j] = vsd(render(mesh, K, T, (h, w)).depth, gt_depth[j], depth, K, diam)
            te = translation_error_m(T, Tg)
            err["mssd"][i, j] = math.inf if te >= diam else mssd(pts, T, Tg, S)
            err["mssd_raw"][i, j] = mssd(pts, T, Tg, S)
            err["mspd"][i, j] = mspd(pts, K, T, Tg, S)
            err["add"][i, j] = add(pts, T, Tg)
            err["adds"][i, j] = adds(pts, T, Tg)
            err["rot"][i, j] = rotation_error_deg(T, Tg)
            err["trans"][i, j] = te
    err["add_s"] = err["adds"] if len(S) > 1 else err["add"]
    return err, err_vsd


@dataclass(frozen=True)
class _Matches:
    """Matched estimates of one (image, object) at each threshold: vsd (taus, thetas), mssd
    (thetas,), mspd (thetas,), add (ADD(-S) < 0.1 d)."""

    vsd: np.ndarray
    mssd: np.ndarray
    mspd: np.ndarray
    add: int


def _match_counts(scores: np.ndarray, err: dict, err_vsd: np.ndarray, diam: float, width: int) -> _Matches:
    """BOP19 greedy matching (metrics.match_greedy) of the scored estimates at every threshold."""
    return _Matches(
        vsd=np.array([[len(match_greedy(scores, err_vsd[:, :, a], th)) for th in VSD_THETAS]
                      for a in range(len(VSD_TAUS))]),
        mssd=np.array([len(match_greedy(scores, err["mssd"], th * diam)) for th in MSSD_THETAS]),
        mspd=np.array([len(match_greedy(scores, err["mspd"], th * width / MSPD_REF_WIDTH_PX)) for th in MSPD_THETAS_PX]),
        add=len(match_greedy(scores, err["add_s"], ADD_THRESHOLD * diam)),
    )


def _top_record(scene: int, im: int, scores: np.ndarray, err: dict, err_vsd: np.ndarray, diam: float) -> dict:
    """Errors (mm / px / deg) of the top-scoring estimate against its closest GT (by MSSD)."""
    i = int(np.argsort(-scores, kind="stable")[0])
    j = int(np.argmin(err["mssd_raw"][i]))
    return {"scene_id": scene, "im_id": im, "gt_index": j, "score": float(scores[i]),
            "add_mm": 1e3 * err["add"][i, j], "adds_mm": 1e3 * err["adds"][i, j],
            "mssd_mm": 1e3 * err["mssd_raw"][i, j], "mspd_px": err["mspd"][i, j],
            "vsd_mean": float(err_vsd[i, j].mean()), "vsd_tau20": float(err_vsd[i, j][3]),
            "rot_err_deg": err["rot"][i, j], "trans_err_mm": 1e3 * err["trans"][i, j],
            "add_s_ok": bool(err["add_s"][i, j] < ADD_THRESHOLD * diam)}


def _new_object_tally() -> dict:
    return {"targets": 0, "estimates": 0, "tp_vsd": 0.0, "tp_mssd": 0.0, "tp_mspd": 0.0, "tp_add": 0, "top": []}


@dataclass
class _Tally:
    """Running true-positive counts over all images, pooled and per object."""

    n_targets: int = 0
    tp_vsd: np.ndarray = field(default_factory=lambda: np.zeros((len(VSD_TAUS), len(VSD_THETAS))))
    tp_mssd: np.ndarray = field(default_factory=lambda: np.zeros(len(MSSD_THETAS)))
    tp_mspd: np.ndarray = field(default_factory=lambda: np.zeros(len(MSPD_THETAS_PX)))
    tp_add: int = 0
    per_obj: dict = field(default_factory=lambda: defaultdict(_new_object_tally))

    def add_targets(self, obj: int, n_gt: int, n_est: int) -> None:
        self.n_targets += n_gt
        po = self.per_obj[obj]
        po["targets"] += n_gt
        po["estimates"] += n_est

    def add_matches(self, obj: int, m: _Matches) -> None:
        po = self.per_obj[obj]
        self.tp_vsd += m.vsd
        po["tp_vsd"] += float(m.vsd.sum()) / m.vsd.size
        self.tp_mssd += m.mssd
        for k in m.mssd:  # one threshold at a time (the float sums of the per-object recall)
            po["tp_mssd"] += k / len(MSSD_THETAS)
        self.tp_mspd += m.mspd
        for k in m.mspd:
            po["tp_mspd"] += k / len(MSPD_THETAS_PX)
        self.tp_add += m.add
        po["tp_add"] += m.add

    def summary(self) -> dict:
        """-> {"targets", "ar", "ar_vsd", "ar_mssd", "ar_mspd", "add_recall", "per_object"}."""
        nt = max(self.n_targets, 1)
        ar_vsd, ar_mssd, ar_mspd = self.tp_vsd.mean() / nt, self.tp_mssd.mean() / nt, self.tp_mspd.mean() / nt
        objs = {}
        for obj, po in sorted(self.per_obj.items()):
            t = max(po["targets"], 1)
            v, m, p = po["tp_vsd"] / t, po["tp_mssd"] / t, po["tp_mspd"] / t
            objs[str(obj)] = {"targets": po["targets"], "estimates": po["estimates"], "ar": (v + m + p) / 3,
                              "ar_vsd": v, "ar_mssd": m, "ar_mspd": p, "add_recall": po["tp_add"] / t, "top": po["top"]}
        return {"targets": self.n_targets, "ar": float((ar_vsd + ar_mssd + ar_mspd) / 3), "ar_vsd": float(ar_vsd),
                "ar_mssd": float(ar_mssd), "ar_mspd": float(ar_mspd), "add_recall": self.tp_add / nt,
                "per_object": objs}


def bench_bop(dataset: str | Path, results_csv: str | Path, out: str | Path | None = None, model_dir: str | Path | None = None,
              iterations: int | None = None, split: str = "test", refiner=None, progress: bool = True,
              command: str | None = None) -> dict:
    """Evaluate a BOP results file before and after scflow2 refinement on a BopDataset.

    dataset: BOP root (split/ and models/); results_csv: BOP results (mm); out: folder for
    bop_eval.md / bop_eval.json / refined.csv (None: nothing written except a temporary CSV);
    model_dir / iterations: scflow2 model (default: bundled) and iterations (default: the
    model's); refiner: a PoseRefiner to use instead. Scores are kept by the refinement, so the
    BOP matching (per image and object, top-scoring estimates matched to GT) is the same
    before and after. Symmetries come from models_info.json only. -> {"before", "after", ...}."""
    from scflow2 import PoseRefiner, default_model_dir
    from scflow2.refine_bop import refine_bop

    t_start = time.perf_counter()
    dataset, results_csv = Path(dataset), Path(results_csv)
    ds = BopDataset(dataset, split=split)
    before = read_results_csv(results_csv)
    model = Path(model_dir) if model_dir is not None else default_model_dir()
    refiner = refiner if refiner is not None else PoseRefiner.from_onnx(model)
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() if out is None else nullcontext(out) as folder:  # refined.csv goes here
        t_ref = time.perf_counter()
        after = refine_bop(refiner, dataset, results_csv, Path(folder) / "refined.csv", split=split,
                           iterations=iterations, quiet=not progress)
        refine_s = time.perf_counter() - t_ref
    obj_ids = _bop_obj_ids(ds, before)
    models = bop_models(ds, obj_ids)
    res = {"before": evaluate_bop(ds, before, models), "after": evaluate_bop(ds, after, models)}
    floor = depth_floor(ds, [(e.scene_id, e.im_id) for e in before], models, model)
    for obj, po in res["after"]["per_object"].items():  # beside the refined pose: how close the depth allows
        for top in po["top"]:
            top["depth_floor_add_mm"] = 1e3 * floor[(top["scene_id"], top["im_id"], int(obj))][top["gt_index"]]
    lmo = "lmo" in dataset.name.lower() or "lm-o" in dataset.name.lower()
    res["meta"] = {"command": command, "dataset": str(dataset), "results": str(results_csv), "model": shown_path(model),
                   "iterations": iterations if iterations is not None else "model default",
                   "estimates": len(before), "refine_s": refine_s,
                   "refine_ms_per_estimate": 1e3 * refine_s / max(len(before), 1),
                   "date": datetime.now().astimezone().isoformat(timespec="seconds"),
                   "symmetric_in_models_info": [o for o in obj_ids if len(models.syms[o]) > 1],
                   "names": {str(o): LMO_NAMES.get(o, "") for o in obj_ids} if lmo else {},
                   "wall_s": time.perf_counter() - t_start, "peak_rss_mib": peak_rss_mib(), "software": software()}
    res["markdown"] = bop_markdown(res, lmo)
    if out is not None:
        (out / "bop_eval.md").write_text(res["markdown"])
        (out / "bop_eval.json").write_text(json.dumps(res, indent=1, default=float))
    return res


def main_bop(argv: Sequence[str] | None = None, prog: str | None = None) -> dict:
    """CLI: evaluate a BOP results file before / after scflow2 refinement (bench_bop)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(prog=prog, description=bench_bop.__doc__.split("\n")[0])
    p.add_argument("--dataset", type=Path, required=True, help="BOP dataset root (holding test/ and models/)")
    p.add_argument("--results", type=Path, required=True, help="BOP results CSV to evaluate and refine")
    p.add_argument("--out", type=Path, default=None, help="folder for bop_eval.md / .json and refined.csv")
    p.add_argument("--split", default="test")
    p.add_argument("--model", type=Path, default=None, help="scflow2 model folder (default: the bundled model)")
    p.add_argument("--iterations", type=int, default=None)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    command = command_line(prog or "python -m scflow2_training.bench_noise bop", argv)
    res = bench_bop(args.dataset, args.results, args.out, args.model, args.iterations, args.split,
                    progress=not args.no_progress, command=command)
    print(res["markdown"])
    return res
