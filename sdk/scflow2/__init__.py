"""scflow2: plug-and-play 6D object pose refiner for RGB-D images (SCFlow2-Lite, ONNX runtime).

Conventions (see README "Conventions"): metres everywhere; poses are (4, 4) float64
T_cam_obj (x_cam = R x_obj + t); OpenCV pinhole camera with pixel centres at integer
coordinates; rgb (H, W, 3) uint8 RGB; depth (H, W) float32 metres, 0 = invalid.
"""

from .errors import InputError, ModelLoadError, Scflow2Error
from .render import Appearance, Light, PreparedMesh
from .refine.candidate import Source, Status
from .refine.config import GuardConfig, RefinerConfig, SelectionRule
from .refine.refiner import PoseRefiner, RefineResult
from .track import MultiObjectTracker, PoseTracker, TrackerConfig, TrackResult, TrackStatus

__version__ = "0.1.0"


def default_model_dir():
    """The bundled default model folder (ships inside the package)."""
    from pathlib import Path

    return Path(__file__).resolve().parent / "models" / "default"


__all__ = ["InputError", "ModelLoadError", "Scflow2Error", "Appearance", "Light", "PreparedMesh", "PoseRefiner",
           "GuardConfig", "RefinerConfig", "SelectionRule", "RefineResult", "Source", "Status", "MultiObjectTracker",
           "PoseTracker", "TrackerConfig", "TrackResult", "TrackStatus", "default_model_dir", "__version__"]
