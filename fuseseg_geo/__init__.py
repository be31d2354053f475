"""fuseseg_geo: differentiable LiDAR-camera geometry for range-image fusion models.

The data flow, one concept per module::

    read_point_cloud (KITTI .bin, nuScenes .pcd.bin, PCD) --> sweep (N, 4) [+ ring column]
    sweep --RangeProjector (SensorSpec: rows from rings, table or scan order)--> RangeImage (data, mask, index, pixel)
    RangeImage + Camera (distortion; LidarCameraCalibration.camera() for KITTI) --> Correspondences
    RangeImage(s) + CameraRig (K cameras, one batched call) --> RigCorrespondences (B, K, M, ...)
    Correspondences --SplineWarp.fit--> PolyharmonicSpline (FPS control points, once per batch)
    features (B, C, h, w) --SplineWarp(features, field, target_size=..., ...)--> features in the other frame
    RigCorrespondences --RigWarp.fit--> RigField; features (B, K, C, h, w) --RigWarp--> merged (B, C, h', w'),
        visibility (B, K, h', w')

Beyond the paper: camera_occlusion_mask (occlusion.py), edge_aware_sampling (edge_sampling.py) and the
exact-where-known HybridField (hybrid.py), each an option of SplineWarp whose default is the paper's behaviour.
"""

__version__ = "0.1.0"

from fuseseg_geo._checks import checks_enabled, set_checks_enabled
from fuseseg_geo.beams import beam_ids_from_scan_order, median_beam_elevations
from fuseseg_geo.calibration import Correspondences, LidarCameraCalibration, read_calibration_file
from fuseseg_geo.camera import Camera
from fuseseg_geo.edge_sampling import depth_discontinuities, edge_aware_sampling
from fuseseg_geo.frames import feature_pixel_centres, frame_to_grid, visibility_mask
from fuseseg_geo.functional import warp_image_polyharmonic
from fuseseg_geo.hybrid import HybridField
from fuseseg_geo.occlusion import OCCLUSION_REFERENCE_FOCAL_PX, camera_occlusion_mask
from fuseseg_geo.padding import pad_correspondences
from fuseseg_geo.pointcloud import read_point_cloud
from fuseseg_geo.range_image import RangeImage, RangeProjector
from fuseseg_geo.rig import CameraRig, RigCorrespondences, read_mmdet3d_info
from fuseseg_geo.rig_warp import RigField, RigWarp
from fuseseg_geo.sampling import farthest_point_sampling
from fuseseg_geo.sensors import SensorSpec
from fuseseg_geo.spline import PolyharmonicSpline, polyharmonic_kernel
from fuseseg_geo.warp import SplineWarp

__all__ = [
    "OCCLUSION_REFERENCE_FOCAL_PX",
    "Camera",
    "CameraRig",
    "Correspondences",
    "HybridField",
    "LidarCameraCalibration",
    "PolyharmonicSpline",
    "RangeImage",
    "RangeProjector",
    "RigCorrespondences",
    "RigField",
    "RigWarp",
    "SensorSpec",
    "SplineWarp",
    "__version__",
    "beam_ids_from_scan_order",
    "camera_occlusion_mask",
    "checks_enabled",
    "depth_discontinuities",
    "edge_aware_sampling",
    "farthest_point_sampling",
    "feature_pixel_centres",
    "frame_to_grid",
    "median_beam_elevations",
    "pad_correspondences",
    "polyharmonic_kernel",
    "read_calibration_file",
    "read_mmdet3d_info",
    "read_point_cloud",
    "set_checks_enabled",
    "visibility_mask",
    "warp_image_polyharmonic",
]
