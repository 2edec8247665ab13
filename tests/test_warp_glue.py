"""The tensor-to-Warp glue: array descriptors from ``wview``, the lean launcher's parameter block
against Warp's own argument packing, and ``launch`` against plain kernels and ``wp.launch``."""

from __future__ import annotations

import gc

import pytest
import torch
import warp as wp

import splatkit._warp
from splatkit._warp import dummy, launch, launch_scope, sort_pairs, warray, wview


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
def test_launch_matches_wp_launch(device):
    """Tensors (a vec2 table, int64 indices, a placeholder), float, int, uint64 and bool-as-int
    scalars: the lean CUDA launcher packs them as wp.launch does; the CPU path is wp.launch."""
    g = torch.Generator().manual_seed(0)
    a = torch.rand(50, 2, generator=g).to(device)
    idx = torch.randint(0, 50, (64,), generator=g).to(device)
    outs = [torch.zeros(64, device=device) for _ in range(2)]
    with launch_scope(a) as dev:
        ins = [a, idx, dummy(float, dev), 2.5, -3, 2**40 + 5, True]
        launch(_mixed_args, 64, ins, [outs[0]], device=dev)
        ref_ins = [wview(a, wp.vec2), wview(idx), wview(dummy(float, dev))] + ins[3:]
        wp.launch(_mixed_args, dim=64, inputs=ref_ins, outputs=[wview(outs[1])], device=dev)
        launch(_mixed_args, 0, ins, [outs[0]], device=dev)  # dim 0: nothing runs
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
def test_launch_adjoint_matches_analytic(device):
    """Warp's generated adjoint through ``launch(..., adjoint=True)``: d(s |a|^2)/da = 2 s a."""
    a = torch.rand(40, 2, generator=torch.Generator().manual_seed(1)).to(device)
    out = torch.zeros(40, device=device)
    v_out = torch.linspace(-1.0, 1.0, 40).to(device)
    v_a = torch.zeros_like(a)
    with launch_scope(a) as dev:
        launch(_scaled_sq, 40, [a, 1.5], [out], device=dev, adj_inputs=[v_a, None], adj_outputs=[v_out], adjoint=True)
    torch.testing.assert_close(v_a, 2.0 * 1.5 * a * v_out[:, None])


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs CUDA"))])
@pytest.mark.parametrize("dtype,end_bit", [(torch.int64, 44), (torch.int32, 13)])
def test_sort_pairs_is_a_stable_sort_by_the_low_bits(device, dtype, end_bit):
    g = torch.Generator().manual_seed(2)
    n = 3000
    keys = torch.randint(0, 1 << (end_bit - 4), (2 * n,), generator=g)  # many ties
    keys[:n] = keys[:n] | (torch.randint(0, 4, (n,), generator=g) << end_bit)  # bits above end_bit: ignored
    keys = keys.to(dtype)
    vals = torch.arange(2 * n, dtype=torch.int32)
    k, v = keys.clone().to(device), vals.clone().to(device)
    with launch_scope(k):
        sort_pairs(k, v, n, end_bit)
    low = keys[:n] & ((1 << end_bit) - 1)
    order = torch.sort(low, stable=True).indices
    assert torch.equal(v[:n].cpu(), vals[:n][order])
    assert torch.equal(k[:n].cpu() & ((1 << end_bit) - 1), low[order])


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


def test_wview_keeps_or_merges_outer_dims():
    src = torch.rand(4, 5, generator=torch.Generator().manual_seed(0))
    out = torch.zeros(4, 5)
    with launch_scope(out) as dev:
        wp.launch(_copy_2d, dim=(4, 5), inputs=[wview(src, ndim=2)], outputs=[wview(out, ndim=None)], device=dev)
    torch.testing.assert_close(out, src + 1.0)
    d = wview(torch.zeros(2, 3, 4, 3), wp.vec3, ndim=2)  # [2, 3, 4] vec3 -> [6, 4]
    assert (d.ndim, tuple(d.shape[:2]), tuple(d.strides[:2])) == (2, (6, 4), (48, 12))


def test_wview_rejects_bad_inputs():
    with pytest.raises(ValueError, match="trailing shape"):
        wview(torch.zeros(4, 2), wp.vec3)
    with pytest.raises(TypeError, match="unsupported dtype"):
        wview(torch.zeros(4, dtype=torch.bool))
    assert warray(torch.zeros(2, 3), wp.vec3).shape == (2,)


@wp.kernel
def _block_args(
    a: wp.array(dtype=wp.vec3),
    m: wp.array2d(dtype=float),
    r: wp.array(dtype=wp.mat33),
    n: int,
    x: float,
    big: wp.int64,
    tag: wp.uint64,
    ids: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    ids[i] = n + int(x) + int(big) + int(tag) + int(a[i][0] + m[i, 0] + r[i][0, 0])


def _assert_packed_as_warp(kernel, block, dim, values, warp_values, keep, adjoint=False):
    """``block`` (filled with ``values``, ``keep`` its copies of the non-contiguous tensors, in
    order) holds, slot by slot, what Warp's own ``pack_arg`` makes of ``warp_values`` (``wp.array``
    views made by ``wp.from_torch``), after Warp's launch bounds for ``dim``."""
    import ctypes

    from warp._src.context import pack_arg
    from warp._src.types import array_t, launch_bounds_t

    raw = bytes(block.buf)
    bounds = launch_bounds_t((dim,))
    assert raw[: ctypes.sizeof(bounds)] == bytes(bounds)
    args = list(kernel.adj.args) * (2 if adjoint else 1)
    copies = iter(keep)
    for i, (arg, v, ref) in enumerate(zip(args, values, warp_values)):
        off = block.offsets[i + 1]
        packed = pack_arg(kernel, arg.type, arg.label, ref, "cpu", adjoint and i >= len(kernel.adj.args))
        if isinstance(packed, array_t):
            ours = array_t.from_buffer_copy(raw[off: off + ctypes.sizeof(array_t)])
            k = packed.ndim
            data = packed.data
            if isinstance(v, torch.Tensor):
                if v.is_contiguous():
                    assert packed.data == v.data_ptr(), arg.label  # the reference views the tensor itself
                else:
                    data = next(copies).data_ptr()  # ours points at its contiguous copy
            assert (ours.data, ours.grad, ours.ndim, list(ours.shape[:k]), list(ours.strides[:k])) == (
                data, 0, k, list(packed.shape[:k]), list(packed.strides[:k])), arg.label
        else:
            assert raw[off: off + ctypes.sizeof(packed)] == bytes(packed), arg.label


@pytest.mark.parametrize("adjoint", [False, True])
def test_param_block_matches_warp_packing(adjoint):
    """The lean launcher's parameter block, slot by slot, against Warp's own packing of the same
    arguments (``pack_arg`` of ``wp.array`` views made by ``wp.from_torch``; its launch bounds):
    flat vectors from a [C, N, 3] tensor, a 2-D array, matrices, a non-contiguous tensor (copied),
    None arrays, int / float / int64 / uint64 values and a wp.array."""
    g = torch.Generator().manual_seed(3)
    a = torch.rand(2, 5, 3, generator=g)
    m = torch.rand(3, 10, generator=g).t()  # [10, 3], non-contiguous
    r = torch.rand(10, 3, 3, generator=g)
    ids = wp.zeros(10, dtype=wp.int32, device="cpu")
    values = [a, m, r, 7, 2.5, -(2**40), 2**63 + 11, ids]
    warp_values = [wp.from_torch(a.reshape(-1, 3), dtype=wp.vec3), wp.from_torch(m.contiguous()),
                   wp.from_torch(r, dtype=wp.mat33), 7, 2.5, -(2**40), 2**63 + 11, ids]
    if adjoint:  # adjoints: None arrays and values, one tensor
        v_r = torch.zeros(10, 3, 3)
        values = values + [None, None, v_r, None, None, None, None, None]
        warp_values = warp_values + [None, None, wp.from_torch(v_r, dtype=wp.mat33)] + [None] * 5
    block = splatkit._warp._ParamBlock(_block_args, adjoint)
    keep = block.fill(33, values)
    assert len(keep) == 1 and torch.equal(keep[0], m.contiguous())  # the copy of m, kept alive
    _assert_packed_as_warp(_block_args, block, 33, values, warp_values, keep, adjoint)
    with pytest.raises(TypeError, match="argument n|argument ids"):
        block.fill(33, values[:7] + [torch.zeros(10)] + values[8:])  # float32 for an int32 array


@wp.kernel
def _vec_value(a: wp.array(dtype=wp.vec3), offset: wp.vec3, out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    out[i] = a[i] + offset


def test_param_block_refuses_composite_values():
    """A vector value parameter is left to wp.launch (the block packs scalars and arrays only)."""
    with pytest.raises(TypeError, match="composite"):
        splatkit._warp._ParamBlock(_vec_value, False)
    a, out = torch.rand(5, 3), torch.zeros(5, 3)
    with launch_scope(a) as dev:
        launch(_vec_value, 5, [a, wp.vec3(1.0, 2.0, 3.0)], [out], device=dev)
    torch.testing.assert_close(out, a + torch.tensor([1.0, 2.0, 3.0]))


def test_param_block_packs_compositing_arguments_as_warp():
    """The parameter block's fill (generated per kernel: plain contiguous tensors packed inline)
    against Warp's own packing, for the compositing kernels' real arguments, also with a
    Parameter, a non-contiguous tensor and None among them."""
    from splatkit import compositing as comp
    from splatkit._warp import _ParamBlock, device_of
    from splatkit.kernels import composite as K

    g = torch.Generator().manual_seed(4)
    means2d, conics = torch.rand(30, 2, generator=g) * 32, torch.rand(30, 3, generator=g)
    opac, colors, depths = torch.rand(30, generator=g), torch.rand(30, 3, generator=g), torch.rand(30, generator=g)
    offsets = torch.zeros(1, 2, 2, dtype=torch.int32)
    flat = torch.arange(30, dtype=torch.int32)
    dev = device_of(means2d)
    L = comp._Layout(means2d, conics, opac, colors, None, 0, depths, None, offsets, None, flat, 32, 32, 16, 2, 32, dev)
    outs = [torch.empty(1, 32, 32, 4), torch.empty(1, 32, 32, 1), torch.empty(1, 32, 32, dtype=torch.int32)]
    fwd_args = [*L.args[:3], L.colors_fwd, *L.args[4:], 0, *outs]
    lanes_fwd, _ = K.composite_kernels(3, True, (0, 0), True, 4, True)
    variants = [fwd_args, list(fwd_args), list(fwd_args)]
    variants[1][0] = torch.nn.Parameter(means2d.clone())  # a subclass: the generic path
    variants[2][1] = torch.rand(3, 30, generator=g).t()  # non-contiguous: copied
    variants[2][6] = None  # a null array
    for kernel in (L.fwd, lanes_fwd):
        block = _ParamBlock(kernel, False)
        for values in variants:
            keep = block.fill(1024, values)
            assert len(keep) == int(not values[1].is_contiguous())
            refs = []
            for arg, v in zip(kernel.adj.args, values):
                if isinstance(v, torch.Tensor):
                    inner = tuple(getattr(arg.type.dtype, "_shape_", ()))
                    t = v.detach().contiguous()
                    refs.append(wp.from_torch(t.reshape((-1,) + inner) if arg.type.ndim == 1 else t,
                                              dtype=arg.type.dtype))
                else:
                    refs.append(v)
            _assert_packed_as_warp(kernel, block, 1024, values, refs, keep)


def test_lean_path_outside_the_tested_warp_falls_back_with_a_warning(monkeypatch):
    import splatkit._warp as W

    assert W.lean_launch_ok()  # the Warp this suite runs on is in the tested range
    monkeypatch.setattr(W, "_LEAN", None)
    monkeypatch.setattr(W, "TESTED_WARP", ((9, 0), (9, 1)))
    with pytest.warns(RuntimeWarning, match="outside the tested range 9.0-9.1"):
        assert not W.lean_launch_ok()
    assert not W.lean_launch_ok()  # decided once


def test_tested_warp_range_matches_the_declared_dependency():
    import re
    from pathlib import Path

    import splatkit._warp as W

    text = (Path(__file__).resolve().parents[1] / "pyproject.toml").read_text()
    lo, hi = re.search(r'"warp-lang>=(\d+\.\d+),<(\d+\.\d+)"', text).groups()
    lo_t = tuple(map(int, lo.split(".")))
    hi_t = tuple(map(int, hi.split(".")))
    assert W.TESTED_WARP[0] == lo_t and (W.TESTED_WARP[1][0], W.TESTED_WARP[1][1] + 1) == hi_t
