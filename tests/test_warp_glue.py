"""The tensor-to-Warp glue: array descriptors from ``wview`` against a plain copy kernel."""

from __future__ import annotations

import gc

import pytest
import torch
import warp as wp

from splatkit._warp import launch_scope, warray, wview


@wp.kernel
def _copy_vec3(src: wp.array(dtype=wp.vec3), dst: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    dst[i] = src[i] * 2.0


@wp.kernel
def _copy_2d(src: wp.array2d(dtype=float), dst: wp.array2d(dtype=float)):
    i, j = wp.tid()
    dst[i, j] = src[i, j] + 1.0


def test_wview_flat_vectors_from_a_non_contiguous_tensor():
    base = torch.arange(60, dtype=torch.float32).reshape(3, 20)
    src = base.t()[:, :3]  # [20, 3], non-contiguous: wview copies it and must keep the copy alive
    assert not src.is_contiguous()
    out = torch.zeros(20, 3)
    with launch_scope(out) as dev:
        desc = wview(src, wp.vec3)
        gc.collect()
        wp.launch(_copy_vec3, dim=20, inputs=[desc], outputs=[wview(out, wp.vec3)], device=dev)
    torch.testing.assert_close(out, src * 2.0)


def test_wview_keeps_shape_when_not_flat():
    src = torch.rand(4, 5, generator=torch.Generator().manual_seed(0))
    out = torch.zeros(4, 5)
    with launch_scope(out) as dev:
        wp.launch(_copy_2d, dim=(4, 5), inputs=[wview(src, flat=False)], outputs=[wview(out, flat=False)], device=dev)
    torch.testing.assert_close(out, src + 1.0)


def test_wview_rejects_bad_inputs():
    with pytest.raises(ValueError, match="trailing shape"):
        wview(torch.zeros(4, 2), wp.vec3)
    with pytest.raises(TypeError, match="unsupported dtype"):
        wview(torch.zeros(4, dtype=torch.uint8))
    assert warray(torch.zeros(2, 3), wp.vec3).shape == (2,)
