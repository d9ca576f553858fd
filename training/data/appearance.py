"""Random appearance for synthetic data: vertex colours, procedural textures, lights.

Procedural textures are albedo functions of the object-frame hit point and normal, mapped
triplanarly (the axis of largest |normal| picks the plane), so they need no UV layout.
Everything is drawn from a numpy Generator: same seed, same appearance.
"""

from __future__ import annotations

from enum import Enum

import numpy as np

from scflow2.render import Appearance, Light


class Texture(Enum):
    NOISE = "noise"
    STRIPES = "stripes"
    CHECKERS = "checkers"
    GRADIENT = "gradient"
    PATCHES = "patches"


def _palette(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) random colours in [0, 1], mixing saturated and muted ones."""
    base = rng.uniform(0, 1, (n, 3))
    grey = base.mean(1, keepdims=True)
    return np.clip(grey + (base - grey) * rng.uniform(0.3, 1.5, (n, 1)), 0, 1)


def _triplanar_uv(x: np.ndarray, n: np.ndarray) -> np.ndarray:
    """x, n: (M, 3) -> (M, 2) planar coordinates on the plane facing the normal (metres)."""
    axis = np.argmax(np.abs(n), axis=1)
    uv = np.empty((len(x), 2))
    for a, (i, j) in enumerate(((1, 2), (0, 2), (0, 1))):
        sel = axis == a
        uv[sel] = x[sel][:, [i, j]]
    return uv


def procedural_texture(kind: Texture, rng: np.random.Generator):
    """-> albedo_fn(xyz_obj (M, 3), normal_obj (M, 3)) -> (M, 3) colours in [0, 1]."""
    cols = _palette(rng, 4)
    freq = rng.uniform(20, 120)  # cycles per metre
    phase = rng.uniform(0, 2 * np.pi, 3)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    waves = rng.normal(size=(6, 3)) * freq / 3
    centres = rng.uniform(-0.1, 0.1, (6, 3))

    def albedo(x: np.ndarray, n: np.ndarray) -> np.ndarray:
        if kind is Texture.STRIPES:
            s = np.sin(2 * np.pi * freq * (x @ direction) + phase[0]) > 0
            return np.where(s[:, None], cols[0], cols[1])
        if kind is Texture.CHECKERS:
            uv = _triplanar_uv(x, n)
            c = (np.floor(uv[:, 0] * freq / 2) + np.floor(uv[:, 1] * freq / 2)) % 2 == 0
            return np.where(c[:, None], cols[0], cols[1])
        if kind is Texture.GRADIENT:
            s = 0.5 + 0.5 * np.sin(2 * np.pi * freq / 4 * (x @ direction) + phase[0])
            return cols[0] * s[:, None] + cols[1] * (1 - s[:, None])
        if kind is Texture.PATCHES:
            d = ((x[:, None, :] - centres[None, :, :]) ** 2).sum(-1)
            return _palette(np.random.default_rng(int(phase[0] * 1e6)), 6)[np.argmin(d, 1)]
        s = np.sin(x @ waves.T + phase[0]).sum(1) / 3  # NOISE: sum of random waves
        s = 0.5 + 0.5 * np.tanh(s)
        return cols[0] * s[:, None] + cols[2] * (1 - s[:, None])

    return albedo


def random_appearance(rng: np.random.Generator, n_vertices: int, own: Appearance | None = None) -> Appearance:
    """A random appearance: the mesh's own texture (if given, 30 %), vertex colours, a
    uniform colour, or a procedural texture."""
    r = rng.uniform()
    if own is not None and (own.texture is not None or own.vertex_colors is not None) and r < 0.3:
        return own
    r = rng.uniform()
    if r < 0.15:
        return Appearance(color=tuple(_palette(rng, 1)[0]))
    if r < 0.35:
        # smooth vertex colours: blend a few palette colours by random vertex weights
        w = rng.dirichlet(np.ones(3) * 0.5, size=n_vertices)
        return Appearance(vertex_colors=w @ _palette(rng, 3))
    kind = list(Texture)[rng.integers(len(Texture))]
    return Appearance(albedo_fn=procedural_texture(kind, rng))


def random_light(rng: np.random.Generator) -> Light:
    """Directional light from the camera's hemisphere, random ambient/diffuse/specular."""
    d = rng.normal(size=3)
    d[2] = -abs(d[2]) - 0.3  # towards the camera side
    d /= np.linalg.norm(d)
    ambient = rng.uniform(0.2, 0.6)
    return Light(
        direction=tuple(d), ambient=ambient, diffuse=rng.uniform(0.3, 1.0 - ambient + 0.3),
        specular=rng.choice([0.0, rng.uniform(0.05, 0.4)]), shininess=rng.uniform(5, 60),
    )


def background_image(rng: np.random.Generator, size: int) -> np.ndarray:
    """(size, size, 3) float32 random background: smooth noise, stripes or blocks."""
    yy, xx = np.mgrid[0:size, 0:size] / size
    cols = _palette(rng, 3)
    kind = rng.integers(3)
    if kind == 0:
        w = rng.normal(size=(4, 2)) * rng.uniform(2, 12)
        s = np.tanh(np.sin(xx[..., None] * w[:, 0] + yy[..., None] * w[:, 1] + rng.uniform(0, 6, 4)).sum(-1))
    elif kind == 1:
        a = rng.uniform(0, np.pi)
        s = np.sign(np.sin((np.cos(a) * xx + np.sin(a) * yy) * rng.uniform(5, 40)))
    else:
        k = rng.integers(2, 10)
        s = ((np.floor(xx * k) + np.floor(yy * k)) % 2) * 2 - 1.0
    s = (s[..., None] + 1) / 2
    return (cols[0] * s + cols[1] * (1 - s)).astype(np.float32)
