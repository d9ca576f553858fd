"""Rendering stage: Embree ray casting of prepared meshes."""

from .mesh import Appearance, PreparedMesh, as_prepared, appearance_from_trimesh
from .raycast import Light, RenderResult, render, render_scene, render_strided, set_render_threads, subsample

__all__ = ["Appearance", "PreparedMesh", "as_prepared", "appearance_from_trimesh", "Light",
           "RenderResult", "render", "render_scene", "render_strided", "set_render_threads", "subsample"]
