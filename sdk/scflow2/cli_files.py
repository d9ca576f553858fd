"""The command line's input files: intrinsics, BOP camera JSON, poses and images, read into metres.

Convention:
    - A value is a file path or the text itself: inline JSON, or numbers separated by spaces or
      commas (a file may hold either).
    - K: the (3, 3) OpenCV pinhole matrix in pixels, from a nested 3x3 or 9 row-major numbers,
      or BOP camera JSON: a dataset's camera.json ({fx, fy, cx, cy, depth_scale, ...}), one
      scene_camera.json entry ({cam_K, depth_scale}) or a whole scene_camera.json
      ({"im_id": entry, ...}, the image picked with `im_id`).
    - depth_scale_mm: as BOP defines it, millimetres of camera Z per depth-PNG unit; depth comes
      back as (H, W) float32 metres, 0 = invalid.
    - A pose comes back as a (4, 4) float64 T_cam_obj (x_cam = R x_obj + t) in metres, from a
      nested 4x4 / 3x4 or 16 / 12 row-major numbers (translation in `units`), or BOP JSON in
      millimetres as BOP writes it: {cam_R_m2c, cam_t_m2c}, one image's list of them, or a
      whole scene_gt.json (the image picked with `im_id`, the object with `obj_id` or `index`).
Every reader raises `CliInputError`, naming the command-line flag and the fix.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .bop import MM_PER_M, pose_from_mm
from .errors import InputError
from .validate import MIN_MEDIAN_DEPTH_M, check_in_front, check_K, check_pose, rotation_deviation

MAX_POSE_DISTANCE_M = 20.0  # farther than this from the camera: a translation in millimetres
MIN_POSE_DISTANCE_M = 0.02  # nearer than this with millimetres declared: a translation in metres


class CliInputError(InputError):
    """A file or value given on the command line cannot be used; the message names the flag and the fix."""


@dataclass(frozen=True)
class Camera:
    """K: (3, 3) float64 pixels; depth_scale_mm: mm per depth unit from the file, None if absent."""

    K: np.ndarray
    depth_scale_mm: float | None = None


@dataclass(frozen=True)
class PoseInput:
    """T_cam_obj: (4, 4) float64 metres, rotation projected onto SO(3); rotation_deviation:
    max |R^T R - I| of the rotation as read (0 for an exact rotation)."""

    T_cam_obj: np.ndarray
    rotation_deviation: float


def load_value(text: str, flag: str) -> Any:
    """text: a path, inline JSON or numbers -> the parsed JSON value or a flat list of floats."""
    inline = text.lstrip()[:1] in ("[", "{") or len(text) > 1024 or "\n" in text
    path = None if inline else Path(text)
    if path is not None and path.is_file():
        try:
            raw = path.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise CliInputError(f"{flag}: cannot read {path} as text ({exc}); pass a JSON or text file.") from None
        where = str(path)
    elif path is not None and (path.suffix.lower() in (".json", ".txt", ".csv") or "/" in text):
        raise CliInputError(f"{flag}: no such file {path}; pass an existing file or the values inline.")
    else:
        raw, where = text, "the inline value"
    if raw.lstrip()[:1] in ("[", "{"):
        try:
            return json.loads(raw)
        except json.JSONDecodeError as exc:
            raise CliInputError(f"{flag}: {where} is not valid JSON ({exc}); fix the file or pass plain numbers.") from None
    try:
        return [float(v) for v in raw.replace(",", " ").split()]
    except ValueError:
        raise CliInputError(f"{flag}: {where} is neither JSON nor a list of numbers; see `scflow2 refine --help` "
                            "for the accepted forms.") from None


def _matrix(value: Any, flag: str, what: str) -> np.ndarray:
    """value: nested or flat JSON numbers -> flat float64 array (finite)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CliInputError(f"{flag}: {what} must hold only numbers in equal-length rows, got {str(value)[:80]}.") from None
    if not np.all(np.isfinite(arr)):
        raise CliInputError(f"{flag}: {what} contains NaN or inf; pass finite numbers.")
    return arr.ravel()


def _number(value: Any, flag: str, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise CliInputError(f"{flag}: {what} must be a finite number, got {value!r}.")
    return float(value)


def is_scene_file(value: Any) -> bool:
    return isinstance(value, dict) and len(value) > 0 and all(str(k).isdigit() for k in value)


def _pick_image(value: dict, im_id: int | None, flag: str, kind: str) -> Any:
    """value: a whole scene_*.json ({"im_id": entry}) -> the entry of `im_id` (or the only one)."""
    if im_id is None:
        if len(value) == 1:
            return next(iter(value.values()))
        ids = ", ".join(sorted(value, key=int)[:5])
        raise CliInputError(f"{flag}: this {kind} lists {len(value)} images ({ids}, ...); pick one with --im-id.")
    if str(im_id) not in value:
        ids = ", ".join(sorted(value, key=int)[:5])
        raise CliInputError(f"{flag}: image {im_id} is not in this {kind} (it lists {ids}, ...); check --im-id.")
    return value[str(im_id)]


def read_camera(text: str, flag: str = "--K", im_id: int | None = None) -> Camera:
    """text: path or inline value (see the module's Convention); im_id: the image of a whole
    scene_camera.json -> Camera."""
    value = load_value(text, flag)
    if is_scene_file(value):
        value = _pick_image(value, im_id, flag, "scene_camera.json")
    scale = None
    if isinstance(value, dict):
        if "cam_K" in value:
            K = _matrix(value["cam_K"], flag, "cam_K")
        elif all(k in value for k in ("fx", "fy", "cx", "cy")):
            fx, fy, cx, cy = (_number(value[k], flag, k) for k in ("fx", "fy", "cx", "cy"))
            K = np.array([fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0])
        else:
            raise CliInputError(f"{flag}: a JSON object needs 'cam_K' (a BOP scene_camera.json entry) or 'fx', 'fy', "
                                f"'cx', 'cy' (a BOP camera.json); got keys {sorted(value)[:8]}.")
        if "depth_scale" in value:
            scale = _number(value["depth_scale"], flag, "depth_scale")
            if scale <= 0:
                raise CliInputError(f"{flag}: depth_scale must be positive (mm per depth unit), got {scale:g}.")
    else:
        K = _matrix(value, flag, "the intrinsics")
    if K.size != 9:
        raise CliInputError(f"{flag}: expected a 3x3 matrix (9 numbers, row-major) or BOP camera JSON, got {K.size} numbers.")
    try:
        return Camera(check_K(K.reshape(3, 3), flag), scale)
    except InputError as exc:
        raise CliInputError(str(exc)) from None


def _pick_object(entries: list, obj_id: int | None, index: int | None, flag: str) -> dict:
    """entries: one image's list of BOP poses -> the entry at `index`, of `obj_id`, or the only one."""
    if not entries or not all(isinstance(e, dict) for e in entries):
        raise CliInputError(f"{flag}: a list of BOP poses must hold objects {{cam_R_m2c, cam_t_m2c, obj_id}}.")
    if index is not None:
        if not 0 <= index < len(entries):
            raise CliInputError(f"{flag}: --pose-index {index} is out of range; this image lists {len(entries)} objects.")
        return entries[index]
    listed = [e.get("obj_id") for e in entries]
    if obj_id is not None:
        hits = [k for k, o in enumerate(listed) if o == obj_id]
        if len(hits) == 1:
            return entries[hits[0]]
        if not hits:
            raise CliInputError(f"{flag}: object {obj_id} is not in this image (it lists obj_id {listed}); check --obj-id.")
        raise CliInputError(f"{flag}: object {obj_id} appears {len(hits)} times (at {hits}); pick one with --pose-index.")
    if len(entries) == 1:
        return entries[0]
    raise CliInputError(f"{flag}: this image lists {len(entries)} objects (obj_id {listed}); pick one with --obj-id "
                        "or --pose-index.")


def _bop_pose(entry: dict, flag: str) -> np.ndarray:
    """entry: {cam_R_m2c: 9 numbers, cam_t_m2c: 3 numbers in mm} -> (4, 4) T_cam_obj, metres."""
    if "cam_R_m2c" not in entry or "cam_t_m2c" not in entry:
        raise CliInputError(f"{flag}: a JSON object needs 'cam_R_m2c' (9 numbers) and 'cam_t_m2c' (3 numbers, mm) as in "
                            f"BOP's scene_gt.json; got keys {sorted(entry)[:8]}.")
    R, t = _matrix(entry["cam_R_m2c"], flag, "cam_R_m2c"), _matrix(entry["cam_t_m2c"], flag, "cam_t_m2c")
    if R.size != 9 or t.size != 3:
        raise CliInputError(f"{flag}: cam_R_m2c needs 9 numbers (row-major) and cam_t_m2c 3 (mm), got {R.size} and {t.size}.")
    return pose_from_mm(R, t)


def read_pose(text: str, flag: str = "--pose", units: str = "m", im_id: int | None = None,
              obj_id: int | None = None, index: int | None = None) -> PoseInput:
    """text: path or inline value (see the module's Convention); units: "m" or "mm", of a
    matrix's translation (BOP JSON is always mm); im_id, obj_id, index: pick one pose from a
    scene_gt.json or an image's list -> PoseInput."""
    value = load_value(text, flag)
    if is_scene_file(value):
        value = _pick_image(value, im_id, flag, "scene_gt.json")
    if isinstance(value, list) and value and isinstance(value[0], dict):
        value = _pick_object(value, obj_id, index, flag)
    if isinstance(value, dict):
        T, units = _bop_pose(value, flag), "mm"
    else:
        flat = _matrix(value, flag, "the pose")
        if flat.size not in (16, 12):
            raise CliInputError(f"{flag}: expected a 4x4 or 3x4 [R | t] matrix (16 or 12 numbers, row-major) or a BOP "
                                f"pose {{cam_R_m2c, cam_t_m2c}}, got {flat.size} numbers.")
        T = np.eye(4)
        T[: flat.size // 4] = flat.reshape(-1, 4)
        if units == "mm":
            T[:3, 3] /= MM_PER_M
    _check_distance(T, units, flag)
    try:
        T_checked = check_pose(T, flag)
        check_in_front(T_checked, flag)
    except InputError as exc:
        raise CliInputError(str(exc)) from None
    return PoseInput(T_checked, rotation_deviation(T))


def _check_distance(T: np.ndarray, units: str, flag: str) -> None:
    """A translation whose length is implausible in the declared units -> a hint at the flag."""
    t = T[:3, 3]
    dist = float(np.linalg.norm(t)) if np.all(np.isfinite(t)) else 0.0
    if units == "m" and dist > MAX_POSE_DISTANCE_M:
        raise CliInputError(f"{flag}: the translation {np.round(t, 3).tolist()} puts the object {dist:.0f} m from the "
                            "camera; it looks like millimetres: pass --pose-units mm.")
    if units == "mm" and 0 < dist < MIN_POSE_DISTANCE_M:
        raise CliInputError(f"{flag}: read as millimetres, the translation puts the object {dist * MM_PER_M:.2f} mm from the "
                            "camera; it looks like metres: pass --pose-units m (BOP's cam_t_m2c is always mm).")


def read_image(path: str, flag: str, flags: int):
    """path: an image file; flag: the flag that named it; flags: cv2.imread flags -> the array."""
    if not Path(path).is_file():
        raise CliInputError(f"{flag}: no such file {path}.")
    img = cv2.imread(path, flags)
    if img is None:
        raise CliInputError(f"{flag}: OpenCV cannot decode {path}; pass a PNG / JPG (16-bit PNG for depth).")
    return img


def depth_scale(flag_mm: float | None, camera: Camera) -> tuple[float, str]:
    """mm per depth-PNG unit and where it came from: --depth-scale-mm, else the camera file's
    depth_scale, else 1."""
    if flag_mm is not None:
        scale = (flag_mm, "--depth-scale-mm")
    elif camera.depth_scale_mm:
        scale = (camera.depth_scale_mm, "the camera file's depth_scale")
    else:
        scale = (1.0, "default")
    if scale[0] <= 0:
        raise CliInputError(f"--depth-scale-mm must be positive (mm per depth unit), got {scale[0]:g}.")
    return scale


def read_rgbd(rgb_path: str, depth_path: str, scale: tuple[float, str], rgb_flag: str = "--rgb",
              depth_flag: str = "--depth") -> tuple[np.ndarray, np.ndarray]:
    """An RGB image and its registered depth PNG -> ((H, W, 3) uint8 RGB, (H, W) float32 metres)."""
    rgb = cv2.cvtColor(read_image(rgb_path, rgb_flag, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    depth = depth_in_metres(read_image(depth_path, depth_flag, cv2.IMREAD_UNCHANGED), *scale)
    if depth.shape != rgb.shape[:2]:
        raise CliInputError(f"{depth_flag} is {depth.shape[1]}x{depth.shape[0]} but {rgb_flag} is {rgb.shape[1]}x"
                            f"{rgb.shape[0]}; pass an image registered to the colour image.")
    return rgb, depth


def depth_in_metres(raw: np.ndarray, scale_mm: float, source: str) -> np.ndarray:
    """raw: (H, W) depth-PNG values; scale_mm: mm per unit -> (H, W) float32 metres, checked."""
    if raw.ndim != 2:
        raise CliInputError(f"--depth has {raw.shape[2]} channels; pass a single-channel depth image (16-bit PNG).")
    depth = raw.astype(np.float32) * np.float32(scale_mm / 1000.0)
    valid = depth[depth > 0]
    median = float(np.median(valid)) if valid.size else 0.0
    if median > 20.0 or 0 < median < MIN_MEDIAN_DEPTH_M:
        raise CliInputError(f"--depth: at {scale_mm:g} mm per unit ({source}) the median depth is {median:.3g} m; pass "
                            "--depth-scale-mm with the millimetres per depth unit (BOP's depth_scale: 1 for a PNG in mm, "
                            "0.1 for YCB-V and T-LESS) or --camera with the dataset's camera JSON.")
    return depth


def depth_scale_note(depth: np.ndarray, K: np.ndarray, T: np.ndarray, scale_mm: float) -> str | None:
    """A note when the depth around the pose's projected origin disagrees with its Z by 3x or more."""
    z = T[2, 3]
    u, v = (K @ (T[:3, 3] / z))[:2].round().astype(int)
    win = depth[max(v - 15, 0):v + 16, max(u - 15, 0):u + 16]
    vals = win[win > 0]
    if vals.size < 10:
        return None
    ratio = float(np.median(vals)) / z
    if 1 / 3 < ratio < 3:
        return None
    return (f"note: the depth around the object reads {np.median(vals):.2f} m but --pose puts it at Z = {z:.2f} m; "
            f"if the pose is right, --depth-scale-mm should be about {scale_mm / ratio:.2g} (now {scale_mm:g}).")
