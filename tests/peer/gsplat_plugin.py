"""pytest plugin of tests/peer/run_gsplat_tests.sh: gsplat 1.5.3's tests with gsplat's CUDA wrappers
(and ``rasterization``) replaced by splatkit's.

gsplat's PyTorch references stay as they are, except that the ones which call a CUDA wrapper
(``_rasterization`` calls ``isect_tiles``; ``_rasterize_to_pixels`` calls
``rasterize_to_indices_in_range``) now call splatkit's; each of those is checked on its own by
gsplat's ``test_isect`` and by splatkit's tests/test_indices.py.
"""

import sys
import types

# gsplat's CUDA extension must never be reached: nothing of it is built
_backend = types.ModuleType("gsplat.cuda._backend")


def _no_cuda(name):
    if name.startswith("__"):
        raise AttributeError(name)
    raise RuntimeError(f"gsplat's own CUDA extension was reached ({name})")


_backend.__getattr__ = _no_cuda
sys.modules["gsplat.cuda._backend"] = _backend

import gsplat.cuda._wrapper as W  # noqa: E402
import gsplat.rendering as R  # noqa: E402

import splatkit  # noqa: E402

SWAP = ["quat_scale_to_covar_preci", "world_to_cam", "proj", "fully_fused_projection", "fully_fused_projection_with_ut",
        "rasterize_to_pixels_eval3d", "isect_tiles", "isect_offset_encode",
        "rasterize_to_pixels", "spherical_harmonics", "rasterize_to_indices_in_range",
        "fully_fused_projection_2dgs", "rasterize_to_pixels_2dgs", "rasterize_to_indices_in_range_2dgs"]
for name in SWAP:
    if hasattr(splatkit, name):
        for module in (W, R):
            if hasattr(module, name):
                setattr(module, name, getattr(splatkit, name))
R.rasterization = splatkit.rasterization
if hasattr(splatkit, "rasterization_2dgs"):
    R.rasterization_2dgs = splatkit.rasterization_2dgs
