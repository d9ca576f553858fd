"""Pictures a person would rather look at: model contours before/after refinement."""

from __future__ import annotations

from typing import NamedTuple, Sequence

import cv2
import numpy as np

from .render import PreparedMesh, render

BEFORE_BGR = (0, 0, 255)  # red
AFTER_BGR = (0, 220, 0)  # green
GT_BGR = (255, 160, 0)  # blue
NOT_OK_BGR = (0, 165, 255)  # orange: a result whose status is not OK


class Layer(NamedTuple):
    """One silhouette of an overlay: mesh at T_cam_obj (4, 4, metres), its contour's BGR colour,
    the legend label, and tag: text written beside the silhouette (e.g. "obj 5: ok"), or None."""

    mesh: PreparedMesh
    T_cam_obj: np.ndarray
    colour: tuple
    label: str
    tag: str | None = None


def contour_mask(mesh: PreparedMesh, K: np.ndarray, T_cam_obj: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W) bool silhouette of the mesh at T_cam_obj."""
    return render(mesh, K, T_cam_obj, size).mask


def crop_square(mask: np.ndarray) -> tuple[int, int, int]:
    """(x0, y0, side) pixels: the square about a silhouette ((H, W) bool, not empty) that
    draw_overlay's crop_side cuts (it may reach past the image border)."""
    ys, xs = np.nonzero(mask)
    r = 0.6 * max(np.ptp(xs), np.ptp(ys)) + 10
    return int(xs.mean() - r), int(ys.mean() - r), int(2 * r)


def draw_overlay(rgb: np.ndarray, K: np.ndarray, layers: Sequence[Layer | tuple], title: str | None = None,
                 crop_side: int | None = None) -> np.ndarray:
    """rgb: (H, W, 3) uint8 RGB; layers: Layers or (mesh, T_cam_obj, BGR colour, label[, tag])
    tuples -> (H, W, 3) uint8 BGR image (for cv2.imwrite) with each silhouette's contour drawn,
    its tag above the silhouette and a legend of the labels. crop_side: a
    (crop_side, crop_side) image instead, a square around all silhouettes (padded past the
    image border), for objects small in the frame."""
    layers = [Layer(*layer) for layer in layers]
    img = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    img = (img * 0.75).astype(np.uint8)
    masks = [contour_mask(layer.mesh, K, layer.T_cam_obj, rgb.shape[:2]).astype(np.uint8) for layer in layers]
    pad, box = 0, None
    if crop_side is not None and np.any(masks):
        x0, y0, side = crop_square(np.any(masks, axis=0))
        pad = side // 2 + 1  # pad so that a crop near the border stays square
        img = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_CONSTANT)
        box = (x0 + pad, y0 + pad, side)  # in the padded image
    legend = {}
    for m, layer in zip(masks, layers):
        contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(img, [c + pad for c in contours], -1, layer.colour, 2, cv2.LINE_AA)
        legend[layer.label] = layer.colour
        if layer.tag and m.any():
            ys, xs = np.nonzero(m)
            _draw_tag(img, layer.tag, (int(xs.min()) + pad, max(int(ys.min()) + pad - 6, 14)), layer.colour)
    if box is not None:
        x0, y0, side = box
        img = cv2.resize(img[y0:y0 + side, x0:x0 + side], (crop_side, crop_side), interpolation=cv2.INTER_AREA)
    y = 22
    if title:
        cv2.putText(img, title, (10, y), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
        y += 22
    for label, colour in legend.items():
        cv2.putText(img, label, (10, y), cv2.FONT_HERSHEY_SIMPLEX, 0.55, colour, 2, cv2.LINE_AA)
        y += 22
    return img


def _draw_tag(img: np.ndarray, text: str, org: tuple[int, int], colour: tuple) -> None:
    """text at org (x, y of its baseline start, pixels) in colour, on a dark outline for contrast."""
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)
