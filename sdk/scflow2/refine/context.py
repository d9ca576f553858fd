"""What a stage may read about one object in one frame: the frame, the prepared mesh, the crop
made at the start pose (ARCHITECTURE section 2, steps 1-3) and the scorer. Built once; stages do
not change it (a crop keeps its network inputs and, when lazy, its full render once first read).

Conventions: poses (4, 4) float64 T_cam_obj of the bounding-box-centred mesh, metres; K (3, 3)
of the full image; the crop's K_crop = A K (crop.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..errors import InputError
from ..geometry.camera import scale_intrinsics
from ..render import Light, PreparedMesh, RenderResult, render, render_strided, subsample
from .candidate import Candidate, Source, Status
from .crop import crop_box_from_pose, warp_depth, warp_rgb
from .inputs import CropInputs, crop_inputs, grid_depth_from_crop, input_mask
from .score import pose_score

SCORE_STRIDE = 2  # candidates are scored on every 2nd crop pixel (the polish's render stride too)


@dataclass(frozen=True, eq=False)
class Frame:
    """rgb: (H, W, 3) uint8; depth: (H, W) float32 metres, 0 = invalid; K: (3, 3); all checked."""

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray


def _kept(obj, name: str, make: Callable):
    """obj.__dict__[name], made by make() on first use (per instance, without functools.cached_property's
    class-wide lock, which would make threads refining different crops wait on each other)."""
    d = obj.__dict__
    if name not in d:
        d[name] = make()
    return d[name]


@dataclass(frozen=True, eq=False)
class Crop:
    """The crop at pose P0. status: OK, or why it cannot be refined (OUT_OF_IMAGE, NOT_VISIBLE,
    NO_DEPTH). The network's inputs (`inputs`, `grid_real_depth`) are made when a network stage
    first reads them, and in a lazy crop the full render at P0 too: a tracker frame that the
    polish alone settles needs only the strided render (`strided`)."""

    P0: np.ndarray
    status: Status
    K_crop: np.ndarray
    K_grid: np.ndarray
    depth_crop: np.ndarray  # observed depth in the crop, unmasked (polish and score mask themselves)
    grid_xyz: np.ndarray
    grid_mask: np.ndarray
    grid_ren_depth: np.ndarray
    mesh: PreparedMesh = field(repr=False)
    rgb_crop: Callable[[], np.ndarray] = field(repr=False)  # -> (S, S, 3) uint8, the observed RGB in the crop
    stride: int  # the network's grid stride
    _strided: dict = field(default_factory=dict, repr=False)  # render stride -> a lazy crop's own strided render

    @property
    def render(self) -> RenderResult:
        """The crop render at P0 (shaded, full size)."""
        return _kept(self, "_render", lambda: _crop_render(self.mesh, self.K_crop, self.P0, self.depth_crop.shape))

    def strided(self, s: int) -> RenderResult:
        """The render at P0 at every s-th crop pixel: a lazy crop's own strided render (the same
        pixels as `render`, render_strided, kept once made), else `render` subsampled."""
        if s in self._strided:
            return self._strided[s]
        if "_render" in self.__dict__ or s == 1:
            return subsample(self.render, s)
        base = next((k for k in sorted(self._strided, reverse=True) if s % k == 0), None)
        self._strided[s] = subsample(self._strided[base], s // base) if base else render_strided(
            self.mesh, self.K_crop, self.P0, self.depth_crop.shape, s)
        return self._strided[s]

    @property
    def inputs(self) -> CropInputs:
        def make():
            ren = self.render
            return crop_inputs(self.rgb_crop(), self.depth_crop, ren.rgb, ren.depth, ren.mask, self.K_crop,
                               self.P0[:3, 3], self.mesh.diameter / 2)
        return _kept(self, "_inputs", make)

    @property
    def grid_real_depth(self) -> np.ndarray:
        return _kept(self, "_grid_real_depth", lambda: grid_depth_from_crop(self.inputs.real_depth_masked, self.stride))

    @property
    def runs_network(self) -> bool:
        return self.status in (Status.OK, Status.NO_DEPTH)


def _crop_render(mesh: PreparedMesh, K_crop: np.ndarray, P0: np.ndarray, size: tuple[int, int]) -> RenderResult:
    """The shaded crop render at P0 (the network's rendered input)."""
    return render(mesh, K_crop, P0, size, light=Light(), background=0.5)


def make_crop(frame: Frame, mesh: PreparedMesh, P0: np.ndarray, rho: float, size: int, stride: int,
              lazy: bool = False) -> Crop:
    """Crop from P0 and render at P0 (the network's inputs follow when read). lazy: the full
    render too, when first read; the status then comes from the strided render where that
    decides it (its pixels are the full render's). Raises InputError when P0 cannot be cropped."""
    box = crop_box_from_pose(mesh, frame.K, P0, rho, size)
    K_crop = box.K_crop(frame.K)
    K_grid = scale_intrinsics(K_crop, stride)
    grid = render(mesh, K_grid, P0, (size // stride, size // stride), shade=False)
    depth_crop = warp_depth(frame.depth, box)
    full = None if lazy else _crop_render(mesh, K_crop, P0, (size, size))
    half = None
    status = Status.OK
    if not box.overlaps(*frame.rgb.shape[:2]):
        status = Status.OUT_OF_IMAGE
    elif grid.mask.sum() == 0:
        status = Status.NOT_VISIBLE
    else:
        valid = depth_crop > 0
        if lazy:  # the strided render's hits are the full render's: valid depth near them decides
            half = render_strided(mesh, K_crop, P0, (size, size), SCORE_STRIDE)
            some = np.zeros_like(valid)
            some[::SCORE_STRIDE, ::SCORE_STRIDE] = half.mask
            full = None if np.any(input_mask(some) & valid) else _crop_render(mesh, K_crop, P0, (size, size))
        if full is not None and not np.any(input_mask(full.mask) & valid):  # the masked real depth (CropInputs) is empty
            status = Status.NO_DEPTH
    crop = Crop(P0, status, K_crop, K_grid, depth_crop, grid.xyz_obj, grid.mask, grid.depth, mesh,
                lambda: warp_rgb(frame.rgb, box), stride, {} if half is None else {SCORE_STRIDE: half})
    if full is not None:
        crop.__dict__["_render"] = full  # made already
    return crop


def croppable(mesh: PreparedMesh, K: np.ndarray, T: np.ndarray, rho: float, size: int) -> bool:
    """Whether the refiner's crop can be made at T (not for a pose partly behind the camera)."""
    try:
        crop_box_from_pose(mesh, K, T, rho, size)
        return True
    except InputError:
        return False


@dataclass(frozen=True, eq=False)
class Context:
    """One object in one frame: its start pose `initial`, the crop there (None when it cannot be
    cropped), the status that crop gives, and whether a mask was given."""

    frame: Frame
    mesh: PreparedMesh
    initial: np.ndarray
    crop: Crop | None
    status: Status
    message: str = ""
    has_mask: bool = False
    deadline: float | None = None  # time.perf_counter() by which the call should end (the budget)

    def fits(self, cost_ms: float, now: float) -> bool:
        """Whether a stage of this typical cost can still run within the budget."""
        return self.deadline is None or now + cost_ms / 1e3 <= self.deadline

    @property
    def runs(self) -> bool:
        """Whether the stages run (the crop is usable)."""
        return self.status is Status.OK

    def score(self, c: Candidate) -> Candidate:
        """c scored in this context's crop (kept if already scored); the strided render is kept."""
        if c.score is not None:
            return c
        cr = self.crop
        if c.source is Source.INITIAL and np.array_equal(c.pose, cr.P0):
            ren = cr.strided(SCORE_STRIDE)  # the crop render made at the start
        else:
            ren = render_strided(self.mesh, cr.K_crop, c.pose, cr.depth_crop.shape, SCORE_STRIDE)
        sc = pose_score(self.mesh, cr.K_crop, c.pose, cr.depth_crop, stride=SCORE_STRIDE, ren=ren).score
        return c.but(score=float(sc), render=ren)


def make_context(frame: Frame, mesh: PreparedMesh, P0: np.ndarray, rho: float, size: int, stride: int,
                 has_mask: bool = False, deadline: float | None = None, lazy: bool = False) -> Context:
    try:
        crop = make_crop(frame, mesh, P0, rho, size, stride, lazy)
    except InputError as exc:  # this object only: the others of refine_many go on
        return Context(frame, mesh, P0, None, Status.INVALID_POSE, str(exc), has_mask, deadline)
    return Context(frame, mesh, P0, crop, crop.status, "", has_mask, deadline)
