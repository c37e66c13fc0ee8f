"""Cameras, poses and the hloc/COLMAP text formats; see the module docstrings for the conventions."""
from .cameras import camera_to_text, make_camera, model_param_names, parse_camera, pinhole_intrinsics, scaled_camera
from .poses import (camera_center, quat_wxyz_to_xyzw, quat_xyzw_to_wxyz, rigid_from_matrix, rigid_from_wxyz_t,
                    rotmat_from_wxyz, wxyz_from_rotmat, wxyz_t_from_rigid)
from .textio import format_pose, read_poses, read_queries, write_poses, write_queries

__all__ = ["camera_center", "camera_to_text", "format_pose", "make_camera", "model_param_names", "parse_camera",
           "pinhole_intrinsics", "quat_wxyz_to_xyzw", "quat_xyzw_to_wxyz", "read_poses", "read_queries",
           "rigid_from_matrix", "rigid_from_wxyz_t", "rotmat_from_wxyz", "scaled_camera", "wxyz_from_rotmat",
           "wxyz_t_from_rigid", "write_poses", "write_queries"]
