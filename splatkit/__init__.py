"""splatkit: Warp-accelerated differentiable Gaussian rasterization for 3D-aware robot pretraining."""

from splatkit.cameras import RollingShutterType
from splatkit.compositing import rasterize_to_pixels
from splatkit.indices import accumulate, rasterize_to_indices_in_range
from splatkit.geometry import (LocalGeometry, curve_codes, knn, local_covariance, local_geometry,
                               mean_neighbor_distance, pca_normals, principal_frames, voxel_downsample)
from splatkit.optimizers import SelectiveAdam
from splatkit.ply import export_splats
from splatkit.projection import fully_fused_projection, proj, quat_scale_to_covar_preci, world_to_cam
from splatkit.projection_ut import (FThetaCameraDistortionParameters, FThetaPolynomialType, UnscentedTransformParameters,
                                   fully_fused_projection_with_ut)
from splatkit.rendering import rasterization
from splatkit.rendering_eval3d import camera_rays, rasterize_to_pixels_eval3d
from splatkit.rendering_2dgs import (accumulate_2dgs, fully_fused_projection_2dgs, rasterization_2dgs,
                                     rasterize_to_indices_in_range_2dgs, rasterize_to_pixels_2dgs)
from splatkit.sh import spherical_harmonics
from splatkit.strategy import DefaultStrategy, MCMCStrategy, Strategy
from splatkit.tiles import isect_offset_encode, isect_tiles

__version__ = "0.1.0"

__all__ = [
    # rasterizer (gsplat 1.5.3 API)
    "rasterization",
    "RollingShutterType",
    "quat_scale_to_covar_preci",
    "world_to_cam",
    "proj",
    "fully_fused_projection",
    "fully_fused_projection_with_ut",
    "UnscentedTransformParameters",
    "FThetaCameraDistortionParameters",
    "FThetaPolynomialType",
    "isect_tiles",
    "isect_offset_encode",
    "rasterize_to_pixels",
    "rasterize_to_pixels_eval3d",
    "camera_rays",
    "spherical_harmonics",
    "rasterize_to_indices_in_range",
    "accumulate",
    "rasterization_2dgs",
    "fully_fused_projection_2dgs",
    "rasterize_to_pixels_2dgs",
    "rasterize_to_indices_in_range_2dgs",
    "accumulate_2dgs",
    # training tools (gsplat 1.5.3 API)
    "Strategy",
    "DefaultStrategy",
    "MCMCStrategy",
    "export_splats",
    "SelectiveAdam",
    # geometry
    "knn",
    "curve_codes",
    "voxel_downsample",
    "local_geometry",
    "LocalGeometry",
    "mean_neighbor_distance",
    "local_covariance",
    "pca_normals",
    "principal_frames",
]
