"""The tensor-to-Warp glue: array descriptors from ``wview`` and the lean ``launch`` against
plain kernels and ``wp.launch``."""

from __future__ import annotations

import gc

import pytest
import torch
import warp as wp

import splatkit._warp
from splatkit._warp import dummy, launch, launch_scope, sort_pairs_i64, warray, wview


@wp.kernel
def _copy_vec3(src: wp.array(dtype=wp.vec3), dst: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    dst[i] = src[i] * 2.0


@wp.kernel
def _copy_2d(src: wp.array2d(dtype=float), dst: wp.array2d(dtype=float)):
    i, j = wp.tid()
    dst[i, j] = src[i, j] + 1.0


@wp.kernel
def _mixed_args(
    a: wp.array(dtype=wp.vec2),
    idx: wp.array(dtype=wp.int64),
    unused: wp.array(dtype=float),
    scale: float,
    shift: int,
    tag: wp.uint64,
    flag: int,
    out: wp.array(dtype=float),
):
    i = wp.tid()
    v = a[int(idx[i])]
    out[i] = (v[0] - v[1]) * scale + float(shift) + float(tag % wp.uint64(7)) + float(flag)


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs CUDA"))])
def test_launch_matches_wp_launch(device, monkeypatch):
    """Arrays (descriptors and a wp.array placeholder), float, int, uint64 and bool-as-int
    scalars: the lean CUDA launcher packs them as wp.launch does; the CPU path is wp.launch."""
    monkeypatch.setattr(splatkit._warp, "LEAN_LAUNCH", True)
    g = torch.Generator().manual_seed(0)
    a = torch.rand(50, 2, generator=g).to(device)
    idx = torch.randint(0, 50, (64,), generator=g).to(device)
    outs = [torch.zeros(64, device=device) for _ in range(2)]
    with launch_scope(a) as dev:
        ins = [wview(a, wp.vec2), wview(idx), dummy(float, dev), 2.5, -3, 2**40 + 5, True]
        launch(_mixed_args, 64, ins, [wview(outs[0])], device=dev)
        wp.launch(_mixed_args, dim=64, inputs=ins, outputs=[wview(outs[1])], device=dev)
        launch(_mixed_args, 0, ins, [wview(outs[0])], device=dev)  # dim 0: nothing runs
        if dev.is_cuda:  # the lean path really ran (a module-level kernel, first launched here)
            assert splatkit._warp._LAUNCHERS.get((_mixed_args, dev.context, 256))
    expected = (a[idx, 0] - a[idx, 1]) * 2.5 - 3.0 + float((2**40 + 5) % 7) + 1.0
    torch.testing.assert_close(outs[0], expected)
    torch.testing.assert_close(outs[1], outs[0], rtol=0, atol=0)


@wp.kernel
def _scaled_sq(a: wp.array(dtype=wp.vec2), s: float, out: wp.array(dtype=float)):
    i = wp.tid()
    out[i] = s * wp.dot(a[i], a[i])


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs CUDA"))])
def test_launch_adjoint_matches_analytic(device, monkeypatch):
    """Warp's generated adjoint through ``launch(..., adjoint=True)``: d(s |a|^2)/da = 2 s a."""
    monkeypatch.setattr(splatkit._warp, "LEAN_LAUNCH", True)
    a = torch.rand(40, 2, generator=torch.Generator().manual_seed(1)).to(device)
    out = torch.zeros(40, device=device)
    v_out = torch.linspace(-1.0, 1.0, 40).to(device)
    v_a = torch.zeros_like(a)
    with launch_scope(a) as dev:
        launch(_scaled_sq, 40, [wview(a, wp.vec2), 1.5], [wview(out)], device=dev,
               adj_inputs=[wview(v_a, wp.vec2), None], adj_outputs=[wview(v_out)], adjoint=True)
    torch.testing.assert_close(v_a, 2.0 * 1.5 * a * v_out[:, None])


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs CUDA"))])
def test_sort_pairs_i64_is_a_stable_sort_by_the_low_bits(device, monkeypatch):
    monkeypatch.setattr(splatkit._warp, "LEAN_LAUNCH", True)
    g = torch.Generator().manual_seed(2)
    n = 3000
    keys = torch.randint(0, 1 << 40, (2 * n,), generator=g)
    keys[:n] = keys[:n] | (torch.randint(0, 4, (n,), generator=g) << 44)  # bits above end_bit: ignored
    vals = torch.arange(2 * n, dtype=torch.int32)
    k, v = keys.clone().to(device), vals.clone().to(device)
    with launch_scope(k):
        sort_pairs_i64(k, v, n, 44)
    low = keys[:n] & ((1 << 44) - 1)
    order = torch.sort(low, stable=True).indices
    assert torch.equal(v[:n].cpu(), vals[:n][order])
    assert torch.equal(k[:n].cpu() & ((1 << 44) - 1), low[order])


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
