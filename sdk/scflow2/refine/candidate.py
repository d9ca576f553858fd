"""The vocabulary of the refine pipeline: a `Candidate` pose, where it came from (`Source`), and
the `Status` a result ends with.

Conventions: poses are (4, 4) float64 T_cam_obj in metres, of the bounding-box-centred mesh
(the refiner works on that and converts back at the end); scores are `score.pose_score`, in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import Enum

import numpy as np

from ..geometry.se3 import nearest_rotation
from ..render import RenderResult

RIGID_TOL = 1e-9  # a proposed pose whose R^T R is further than this from I is re-orthonormalised


class Status(str, Enum):
    """What a RefineResult's pose is. Only OK is a refined (or depth-confirmed) pose; every other
    status comes with a message that says why and what to try."""

    OK = "ok"  # refined, or the input confirmed by the depth (see RefineResult.chosen)
    UNSUPPORTED = "unsupported"  # the depth supports neither the input nor any refined pose: input returned
    DIVERGED = "diverged"  # the network's pose failed the guard; the input (or its depth polish) returned
    NO_DEPTH = "no_depth"  # no valid depth on the object in its crop: input returned unchanged
    OUT_OF_IMAGE = "out_of_image"  # the crop does not overlap the image: input returned unchanged
    NOT_VISIBLE = "not_visible"  # the mesh renders to no grid cell at the input: input returned unchanged
    INVALID_POSE = "invalid_pose"  # the input cannot be cropped (partly behind the camera, < 4 px): returned unchanged


STATUS_MESSAGES = {
    Status.UNSUPPORTED: "the observed depth supports neither the initial pose nor any refined pose (score {score:.2f}); "
                        "initial pose returned: a wrong detection or a wrong mesh? check the estimate, or pass mask=",
    Status.DIVERGED: "the network's pose was implausible ({why}); the initial pose (or its depth polish) was returned: "
                     "a far-off estimate? try mask= or a better initial pose",
    Status.NO_DEPTH: "no valid depth on the object in its crop; initial pose returned unchanged: check the depth image "
                     "(units, registration to the RGB image) and that the object is in range of the sensor",
    Status.OUT_OF_IMAGE: "the object's crop does not overlap the image at the initial pose; initial pose returned "
                         "unchanged: check K and the pose's units and frame (T_cam_obj, metres)",
    Status.NOT_VISIBLE: "the mesh renders to nothing in its crop at the initial pose; initial pose returned unchanged: "
                        "check the mesh's units and the pose",
}


class Source(str, Enum):
    """Which candidate a pose is (RefineResult.chosen): the stage that proposed it."""

    INITIAL = "initial"  # the input (re-centred on the mask when one was given and it missed it)
    POLISHED_INITIAL = "polished initial"  # the input's depth polish
    NETWORK = "network"  # the network's pose
    POLISHED = "polished"  # the depth polish of a refined pose (the network's, usually)
    REGISTERED = "registered"  # nearest-neighbour ICP of a poorly scoring pose
    MULTISTART = "multistart"  # the network run again from turned and shifted starts
    TURNED = "turned"  # the pose turned about the mesh's principal axis, polished
    RELOCATED = "relocated"  # the pipeline's result from a start found on the depth edges

    @property
    def is_input(self) -> bool:
        """The input itself or its polish: what every refined pose must beat by the margin."""
        return self in (Source.INITIAL, Source.POLISHED_INITIAL)


@dataclass(frozen=True, eq=False)
class Candidate:
    """pose: (4, 4) T_cam_obj; source: the stage that proposed it; score: pose_score in the
    object's crop (None until scored); floor: it is returned only if it scores at least this;
    base, via: the candidate it refines and how ("polish" or "register"; the selection's tolerance
    rule); rejected: the guard's reason, or for a refinement that did not improve on its base
    select.NO_BETTER ("" when it passed); confidence: the network's, for a network end pose;
    trajectory: the network's poses that led to it; render: the strided render it was scored
    with (reused by a polish of it); weak_dofs: for a polish, the directions its depth could not
    observe (PolishResult.weak_dofs)."""

    pose: np.ndarray
    source: Source
    score: float | None = None
    floor: float = 0.0
    base: Candidate | None = None
    via: str = ""
    rejected: str = ""
    confidence: float | None = None
    trajectory: tuple[np.ndarray, ...] = ()
    render: RenderResult | None = None
    weak_dofs: int | None = None

    def __post_init__(self):
        P = self.pose
        if np.all(np.isfinite(P)) and np.abs(P[:3, :3].T @ P[:3, :3] - np.eye(3)).max() > RIGID_TOL:
            P = np.array(P, np.float64)
            P[:3, :3] = nearest_rotation(P[:3, :3])  # compositions accumulate rounding: stay exactly rigid
            object.__setattr__(self, "pose", P)

    def but(self, **changes) -> Candidate:
        return replace(self, **changes)
