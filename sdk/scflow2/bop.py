"""BOP dataset and results I/O: the one place where millimetres become metres.

Convention:
    - Files on disk follow the BOP layout and units: `cam_t_m2c`, symmetry offsets and
      translations, diameters and model vertices in millimetres; depth PNGs hold uint16 values
      that times `depth_scale` give millimetres of camera Z.
    - Everything this module returns is in metres and float64 (depth: float32): a pose is a
      (4, 4) T_cam_obj mapping object points into the camera frame, x_cam = R x_obj + t.
    - Images: rgb (H, W, 3) uint8 in RGB order; depth (H, W) float32 camera Z in metres,
      0 = no measurement. K is the (3, 3) OpenCV pinhole matrix (pixel centres at integers).
    - Results CSV (`scene_id,im_id,obj_id,score,R,t,time`): R is 9 row-major numbers, t three
      numbers in mm, time in seconds (-1 = unknown). Translations are converted by shifting
      the decimal point of the text (exact), so write -> read returns identical floats.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import cv2
import numpy as np
import trimesh

from .errors import InputError

MM_PER_M = 1000.0
CSV_HEADER = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")


@dataclass(frozen=True, eq=False)
class ContinuousSymmetry:
    """A rotation symmetry about `axis` (3,) through the point `offset_m` (3,) metres, object frame."""

    axis: np.ndarray
    offset_m: np.ndarray


@dataclass(frozen=True, eq=False)
class ModelInfo:
    """One `models_info.json` entry in metres; symmetries_discrete are (4, 4) with t in metres."""

    obj_id: int
    diameter_m: float
    symmetries_discrete: tuple[np.ndarray, ...] = ()
    symmetries_continuous: tuple[ContinuousSymmetry, ...] = ()


@dataclass(frozen=True, eq=False)
class GtInstance:
    """One `scene_gt.json` entry: obj_id and the (4, 4) float64 T_cam_obj in metres."""

    obj_id: int
    T_cam_obj: np.ndarray


@dataclass(frozen=True, eq=False)
class BopEstimate:
    """One results-CSV row: T_cam_obj (4, 4) float64 metres; time_s seconds, -1 = unknown."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    T_cam_obj: np.ndarray
    time_s: float = -1.0


# ---------------------------------------------------------------- small helpers


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def pose_from_mm(R: Sequence[float], t_mm: Sequence[float]) -> np.ndarray:
    """R: 9 row-major numbers; t_mm: 3 numbers, mm -> (4, 4) float64 T_cam_obj in metres (a new array)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(t_mm, dtype=np.float64) / MM_PER_M
    return T


def pose_to_bop(T: np.ndarray) -> dict:
    """(4, 4) T_cam_obj metres -> {"cam_R_m2c": 9 row-major numbers, "cam_t_m2c": 3 numbers in mm}."""
    T = np.asarray(T, dtype=np.float64)
    return {"cam_R_m2c": T[:3, :3].ravel().tolist(), "cam_t_m2c": (T[:3, 3] * MM_PER_M).tolist()}


def _mm_text_to_m(text: str) -> float:
    """text: a decimal number in mm -> metres, rounded once (exact decimal shift by 3)."""
    return float(Decimal(text).scaleb(-3))


def _m_to_mm_text(value_m: float) -> str:
    """value_m: metres -> shortest mm text that `_mm_text_to_m` maps back to the same float."""
    return format(Decimal(repr(float(value_m))).scaleb(3).normalize(), "f")


def _read_json(path: Path, what: str) -> Any:
    if not path.is_file():
        raise InputError(f"{what} not found at {path}; check the BOP root folder and split name.")
    try:
        with path.open() as f:
            return json.load(f)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path} is not valid JSON ({exc}); re-download or regenerate it.") from None


def _numbers(values: Any, count: int, where: str) -> list[float]:
    """values: a JSON list -> `count` finite floats, or InputError naming `where`."""
    if not isinstance(values, (list, tuple)) or len(values) != count:
        raise InputError(f"{where} must be a list of {count} numbers, got {values!r}.")
    try:
        out = [float(v) for v in values]
    except (TypeError, ValueError):
        raise InputError(f"{where} must hold numbers, got {values!r}.") from None
    if not all(math.isfinite(v) for v in out):
        raise InputError(f"{where} contains NaN or inf: {values!r}.")
    return out


def _model_info(obj_id: int, entry: dict, where: str) -> ModelInfo:
    """entry: one models_info.json value (mm) -> ModelInfo (metres)."""
    if "diameter" not in entry:
        raise InputError(f"{where} has no 'diameter'; BOP models_info.json lists it in mm.")
    (diameter_mm,) = _numbers([entry["diameter"]], 1, f"{where}.diameter")
    disc = []
    for i, sym in enumerate(entry.get("symmetries_discrete", [])):
        S = np.asarray(_numbers(sym, 16, f"{where}.symmetries_discrete[{i}]")).reshape(4, 4)
        S[:3, 3] /= MM_PER_M
        disc.append(_frozen(S))
    cont = []
    for i, sym in enumerate(entry.get("symmetries_continuous", [])):
        w = f"{where}.symmetries_continuous[{i}]"
        if not isinstance(sym, dict) or "axis" not in sym or "offset" not in sym:
            raise InputError(f"{w} must be {{'axis': [3 numbers], 'offset': [3 numbers, mm]}}.")
        axis = np.asarray(_numbers(sym["axis"], 3, f"{w}.axis"))
        if np.linalg.norm(axis) == 0:
            raise InputError(f"{w}.axis is the zero vector; give the symmetry axis direction.")
        offset = np.asarray(_numbers(sym["offset"], 3, f"{w}.offset")) / MM_PER_M
        cont.append(ContinuousSymmetry(_frozen(axis), _frozen(offset)))
    return ModelInfo(obj_id, diameter_mm / MM_PER_M, tuple(disc), tuple(cont))


# ---------------------------------------------------------------- dataset


class BopDataset:
    """A BOP dataset folder: root/{split}/{scene:06d}/..., root/{models_dir}/obj_{id:06d}.ply."""

    def __init__(self, root: str | Path, split: str = "test", models_dir: str = "models") -> None:
        """root: dataset folder; split: sub-folder of the scenes; models_dir: sub-folder of plys."""
        self.root = Path(root)
        self.split_dir = self.root / split
        self.models_dir = self.root / models_dir
        if not self.split_dir.is_dir():
            raise InputError(
                f"BOP split folder {self.split_dir} does not exist; pass the dataset root "
                f"(the folder holding '{split}/' and '{models_dir}/') and the right split."
            )
        self._cache: dict[Path, Any] = {}

    # -- json files, cached per path
    def _json(self, path: Path, what: str) -> Any:
        if path not in self._cache:
            self._cache[path] = _read_json(path, what)
        return self._cache[path]

    def _scene_file(self, scene_id: int, name: str) -> dict:
        return self._json(self.split_dir / f"{scene_id:06d}" / name, f"BOP {name}")

    def _image_entry(self, scene_id: int, im_id: int, name: str) -> Any:
        data = self._scene_file(scene_id, name)
        if str(im_id) not in data:
            raise InputError(f"image {im_id} is not listed in scene {scene_id}'s {name}.")
        return data[str(im_id)]

    def scene_ids(self) -> list[int]:
        """-> sorted scene ids (folders of the split with a scene_camera.json)."""
        return sorted(int(p.name) for p in self.split_dir.iterdir()
                      if p.name.isdigit() and (p / "scene_camera.json").is_file())

    def im_ids(self, scene_id: int) -> list[int]:
        """scene_id -> sorted image ids listed in its scene_camera.json."""
        return sorted(int(k) for k in self._scene_file(scene_id, "scene_camera.json"))

    def camera(self, scene_id: int, im_id: int) -> np.ndarray:
        """scene_id, im_id -> K (3, 3) float64 intrinsics, pixels."""
        entry = self._image_entry(scene_id, im_id, "scene_camera.json")
        where = f"scene {scene_id} scene_camera.json['{im_id}'].cam_K"
        return _frozen(np.asarray(_numbers(entry.get("cam_K"), 9, where)).reshape(3, 3))

    def depth_scale(self, scene_id: int, im_id: int) -> float:
        """scene_id, im_id -> depth_scale: mm per depth-PNG unit (1.0 when absent)."""
        entry = self._image_entry(scene_id, im_id, "scene_camera.json")
        where = f"scene {scene_id} scene_camera.json['{im_id}'].depth_scale"
        return _numbers([entry.get("depth_scale", 1.0)], 1, where)[0]

    def gt(self, scene_id: int, im_id: int) -> list[GtInstance]:
        """scene_id, im_id -> ground-truth instances in scene_gt.json order (metres)."""
        out = []
        for k, e in enumerate(self._image_entry(scene_id, im_id, "scene_gt.json")):
            where = f"scene {scene_id} scene_gt.json['{im_id}'][{k}]"
            R = _numbers(e.get("cam_R_m2c"), 9, f"{where}.cam_R_m2c")
            t = _numbers(e.get("cam_t_m2c"), 3, f"{where}.cam_t_m2c")
            obj_id = _numbers([e.get("obj_id")], 1, f"{where}.obj_id")[0]
            out.append(GtInstance(int(obj_id), _frozen(pose_from_mm(R, t))))
        return out

    def gt_info(self, scene_id: int, im_id: int) -> list[dict] | None:
        """scene_id, im_id -> scene_gt_info.json entries (bbox_obj/bbox_visib in pixels as
        [x, y, w, h], px_count_*, visib_fract), aligned with `gt`; None when the file is absent."""
        if not (self.split_dir / f"{scene_id:06d}" / "scene_gt_info.json").is_file():
            return None
        return list(self._image_entry(scene_id, im_id, "scene_gt_info.json"))

    def _image_path(self, scene_id: int, im_id: int, kind: str) -> Path:
        folder = self.split_dir / f"{scene_id:06d}" / kind
        for ext in (".png", ".jpg", ".tif"):
            if (folder / f"{im_id:06d}{ext}").is_file():
                return folder / f"{im_id:06d}{ext}"
        raise InputError(f"no {kind} image {im_id:06d}.png/.jpg/.tif in {folder}.")

    def rgb(self, scene_id: int, im_id: int) -> np.ndarray:
        """scene_id, im_id -> (H, W, 3) uint8 image in RGB order."""
        path = self._image_path(scene_id, im_id, "rgb")
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise InputError(f"OpenCV cannot decode {path}; the file is corrupt or not an image.")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def depth(self, scene_id: int, im_id: int) -> np.ndarray:
        """scene_id, im_id -> (H, W) float32 camera Z in metres, 0 = no measurement."""
        path = self._image_path(scene_id, im_id, "depth")
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.ndim != 2 or raw.dtype != np.uint16:
            got = "nothing" if raw is None else f"{raw.dtype} {raw.shape}"
            raise InputError(f"{path} must be a single-channel uint16 depth PNG, got {got}.")
        mm = raw.astype(np.float64) * self.depth_scale(scene_id, im_id)
        return (mm / MM_PER_M).astype(np.float32)

    def model_path(self, obj_id: int) -> Path:
        """obj_id -> path of models/obj_{obj_id:06d}.ply (vertices in mm)."""
        return self.models_dir / f"obj_{obj_id:06d}.ply"

    def load_mesh(self, obj_id: int) -> trimesh.Trimesh:
        """obj_id -> trimesh.Trimesh with vertices in metres (vertex order as in the file)."""
        path = self.model_path(obj_id)
        if not path.is_file():
            raise InputError(f"model of object {obj_id} not found at {path}; check models_dir.")
        mesh = trimesh.load(path, force="mesh", process=False)
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise InputError(f"{path} holds no triangle mesh; BOP models are triangulated plys.")
        mesh.apply_scale(1.0 / MM_PER_M)
        return mesh

    def obj_ids(self) -> list[int]:
        """-> sorted object ids listed in models_info.json."""
        return sorted(int(k) for k in self._models_info())

    def _models_info(self) -> dict:
        return self._json(self.models_dir / "models_info.json", "BOP models_info.json")

    def model_info(self, obj_id: int) -> ModelInfo:
        """obj_id -> ModelInfo: diameter and symmetries in metres."""
        info = self._models_info()
        if str(obj_id) not in info:
            raise InputError(f"object {obj_id} is not in {self.models_dir / 'models_info.json'}.")
        return _model_info(obj_id, info[str(obj_id)], f"models_info.json['{obj_id}']")


# ---------------------------------------------------------------- results CSV


def _parse_row(row: list[str], where: str) -> BopEstimate:
    """row: the 7 CSV fields of one estimate -> BopEstimate (metres)."""
    if len(row) != len(CSV_HEADER):
        raise InputError(
            f"{where} has {len(row)} comma-separated fields, need 7 "
            f"({','.join(CSV_HEADER)}); R and t are space-separated inside their field."
        )
    try:
        ids = [int(row[i]) for i in range(3)]
    except ValueError:
        raise InputError(f"{where}: scene_id, im_id, obj_id must be integers, got {row[:3]}.") from None
    R_txt, t_txt = row[4].split(), row[5].split()
    if len(R_txt) != 9 or len(t_txt) != 3:
        raise InputError(f"{where}: R needs 9 numbers (row-major) and t 3 numbers (mm), got "
                         f"{len(R_txt)} and {len(t_txt)}.")
    try:
        score, time_s = float(row[3]), float(row[6])
        R = [float(v) for v in R_txt]
        t_m = [_mm_text_to_m(v) for v in t_txt]
    except (ValueError, InvalidOperation):
        raise InputError(f"{where}: score, R, t and time must be numbers, got {row[3:]}.") from None
    if not all(math.isfinite(v) for v in [score, time_s, *R, *t_m]):
        raise InputError(f"{where} contains NaN or inf; write finite numbers (time -1 if unknown).")
    T = np.eye(4)
    T[:3, :3] = np.reshape(R, (3, 3))
    T[:3, 3] = t_m
    return BopEstimate(ids[0], ids[1], ids[2], score, _frozen(T), time_s)


def _csv_lines(path: Path) -> Iterator[tuple[int, list[str]]]:
    """path: BOP results CSV -> (line number, stripped fields) of each data line."""
    if not path.is_file():
        raise InputError(f"results CSV not found at {path}; pass the path of a BOP results file.")
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    for line_no, row in enumerate(rows, start=1):
        if not row or all(not c.strip() for c in row):
            continue
        if line_no == 1 and [c.strip() for c in row] == list(CSV_HEADER):
            continue
        yield line_no, [c.strip() for c in row]


def read_results_csv(path: str | Path) -> list[BopEstimate]:
    """path: BOP results CSV (header optional, t in mm) -> estimates in file order, metres."""
    path = Path(path)
    return [_parse_row(row, f"{path} line {n}") for n, row in _csv_lines(path)]


def read_results_csv_skipping(path: str | Path) -> tuple[list[BopEstimate], list[str]]:
    """path: BOP results CSV -> (the estimates of its well-formed lines in file order, one message
    per malformed line). Raises InputError when no line is well-formed."""
    path = Path(path)
    out, bad = [], []
    for n, row in _csv_lines(path):
        try:
            out.append(_parse_row(row, f"{path} line {n}"))
        except InputError as exc:
            bad.append(str(exc))
    if bad and not out:
        raise InputError(f"no line of {path} is a BOP results row; the first: {bad[0]}")
    return out, bad


def parse_results_row(fields: Sequence[str], where: str) -> BopEstimate:
    """fields: the 7 text fields of one results row (t in mm); where: named in errors -> BopEstimate (metres)."""
    return _parse_row([str(c).strip() for c in fields], where)


def format_results_row(est: BopEstimate) -> list[str]:
    """est: T_cam_obj in metres -> its 7 results-CSV text fields (t in mm), as write_results_csv writes them."""
    return _format_row(est, 0)


def _format_row(est: BopEstimate, k: int) -> list[str]:
    T = np.asarray(est.T_cam_obj, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(f"estimates[{k}].T_cam_obj must be a finite (4, 4) pose in metres.")
    if not (math.isfinite(est.score) and math.isfinite(est.time_s)):
        raise InputError(f"estimates[{k}] has a non-finite score or time_s (use -1 if unknown).")
    R = " ".join(repr(float(v)) for v in T[:3, :3].ravel())
    t = " ".join(_m_to_mm_text(v) for v in T[:3, 3])
    ids = (int(est.scene_id), int(est.im_id), int(est.obj_id))
    return [*map(str, ids), repr(float(est.score)), R, t, repr(float(est.time_s))]


def write_results_csv(path: str | Path, estimates: Iterable[BopEstimate]) -> None:
    """path: output CSV (parent folders created); estimates: T_cam_obj in metres -> BOP CSV in mm."""
    rows = [_format_row(e, k) for k, e in enumerate(estimates)]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(CSV_HEADER)
        writer.writerows(rows)
