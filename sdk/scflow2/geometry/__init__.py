"""Geometry stage: SE(3) and pinhole camera maths (float64 numpy, metres)."""

from .camera import backproject, depth_to_xyz, pixel_grid, pixel_rays, project, scale_intrinsics
from .se3 import (
    POSE_UPDATE_F, apply_pose_update, make_pose, matrix_to_rot6d, nearest_rotation, perturb_pose, pose_update_target,
    random_rotation, rot6d_to_matrix, rotation_angle_deg, se3_act, se3_adjoint, se3_compose,
    se3_exp, se3_inverse, se3_log, so3_exp, so3_log,
)
