"""Regression tests for crashes, hangs and degenerate inputs found by fuzzing the public API.

Cases that could crash or hang the interpreter run in a subprocess with a timeout.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from splatkit import fully_fused_projection, isect_offset_encode, isect_tiles, rasterization, rasterize_to_pixels


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run(code: str, timeout: float = 120.0, env: dict | None = None) -> subprocess.CompletedProcess:
    full_env = dict(os.environ, **(env or {}))
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=full_env)


def _scene(n: int = 64, seed: int = 0, size: int = 64):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * 0.4 + torch.tensor([0.0, 0.0, 3.0])
    quats = torch.randn(n, 4, generator=g)
    scales = torch.rand(n, 3, generator=g) * 0.1 + 0.02
    opac = torch.rand(n, generator=g) * 0.8 + 0.1
    colors = torch.rand(n, 3, generator=g)
    vm = torch.eye(4)[None]
    f = size * 0.8
    K = torch.tensor([[[f, 0.0, size / 2], [0.0, f, size / 2], [0.0, 0.0, 1.0]]])
    return means, quats, scales, opac, colors, vm, K


# ------------------------------------------------------------------------------------------------
# out-of-range indices in the low-level compositing op


def _low_level_inputs():
    means, quats, scales, opac, colors, vm, K = _scene()
    _, _, meta = rasterization(means, quats, scales, opac, colors, vm, K, 64, 64, packed=False)
    return meta, colors


@pytest.mark.parametrize("case", ["flat+1e6", "flat+100", "flat-1", "offs=1e9", "offs<0", "offs random"])
def test_rasterize_to_pixels_rejects_out_of_range_indices(case):
    meta, colors = _low_level_inputs()
    flat, offs = meta["flatten_ids"].clone(), meta["isect_offsets"].clone()
    n = meta["means2d"].shape[1]
    if case == "flat+1e6":
        flat += 10**6
    elif case == "flat+100":
        flat[-1] = n + 100
    elif case == "flat-1":
        flat[0] = -1
    elif case == "offs=1e9":
        offs.view(-1)[1:] = 10**9
    elif case == "offs<0":
        offs.view(-1)[3] = -5
    else:
        offs = torch.randint(0, flat.numel() + 1, offs.shape, generator=torch.Generator().manual_seed(1), dtype=torch.int32)
    name = "flatten_ids" if case.startswith("flat") else "isect_offsets"
    with pytest.raises(ValueError, match=name):
        rasterize_to_pixels(meta["means2d"], meta["conics"], colors[None].expand(1, n, 3), meta["opacities"], 64, 64, 16,
                            offs, flat)


def test_rasterize_to_pixels_with_bad_indices_does_not_crash_the_interpreter():
    r = _run("""
        import torch, sys
        sys.path.insert(0, "tests")
        from test_hardening import _low_level_inputs
        from splatkit import rasterize_to_pixels
        meta, colors = _low_level_inputs()
        n = meta["means2d"].shape[1]
        for flat, offs in ((meta["flatten_ids"] + 10**6, meta["isect_offsets"]),
                           (meta["flatten_ids"], meta["isect_offsets"].view(-1).clone().fill_(10**9).view_as(meta["isect_offsets"]))):
            try:
                rasterize_to_pixels(meta["means2d"], meta["conics"], colors[None].expand(1, n, 3), meta["opacities"],
                                    64, 64, 16, offs, flat)
            except ValueError:
                pass
        print("survived")
    """)
    assert r.returncode == 0 and "survived" in r.stdout, r.stderr[-2000:]


def test_rasterize_to_pixels_still_matches_rasterization_on_valid_input():
    means, quats, scales, opac, colors, vm, K = _scene()
    render, alpha, meta = rasterization(means, quats, scales, opac, colors, vm, K, 64, 64, packed=False)
    n = means.shape[0]
    r2, a2 = rasterize_to_pixels(meta["means2d"], meta["conics"], colors[None].expand(1, n, 3).contiguous(),
                                 meta["opacities"], 64, 64, 16, meta["isect_offsets"], meta["flatten_ids"])
    assert torch.equal(render, r2) and torch.equal(alpha, a2)


# ------------------------------------------------------------------------------------------------
# fork safety of the CPU thread pool


_FORK_CASE = """
    import os, torch
    from splatkit import knn, rasterization
    def work():
        g = torch.Generator().manual_seed(0)
        N = 200
        means = torch.randn(N, 3, generator=g) * 0.3 + torch.tensor([0.0, 0.0, 3.0])
        K = torch.tensor([[[100.0, 0, 64], [0, 100.0, 64], [0, 0, 1]]])
        r, _, _ = rasterization(means, torch.randn(N, 4, generator=g), torch.rand(N, 3, generator=g) * 0.1,
                                torch.rand(N, generator=g), torch.rand(N, 3, generator=g), torch.eye(4)[None], K, 128, 128)
        d, i = knn(torch.rand(40000, 3, generator=g), 8)
        return r, i
    ref = work()  # the parent's pool is running now
"""


def test_cpu_pool_survives_fork():
    r = _run(_FORK_CASE + """
    pid = os.fork()
    if pid == 0:
        torch.set_num_threads(1)  # as a DataLoader worker does: OpenMP itself is not fork-safe
        r, i = work()
        os._exit(0 if torch.equal(r, ref[0]) and torch.equal(i, ref[1]) else 3)
    _, status = os.waitpid(pid, 0)
    print("child", os.waitstatus_to_exitcode(status))
    """, timeout=180, env={"SPLATKIT_CPU_THREADS": "2"})
    assert r.returncode == 0 and "child 0" in r.stdout, (r.stdout, r.stderr[-2000:])


def test_dataloader_worker_renders():
    r = _run(_FORK_CASE + """
    class Renders(torch.utils.data.Dataset):
        def __len__(self):
            return 2
        def __getitem__(self, i):
            return work()[0]
    loader = torch.utils.data.DataLoader(Renders(), batch_size=1, num_workers=1, timeout=120,
                                         multiprocessing_context="fork")
    out = [b[0] for b in loader]
    print("ok", all(torch.equal(o, ref[0]) for o in out))
    """, timeout=240, env={"SPLATKIT_CPU_THREADS": "2"})
    assert r.returncode == 0 and "ok True" in r.stdout, (r.stdout, r.stderr[-2000:])


def test_cpu_threads_setting_is_checked():
    r = _run("""
        from splatkit import knn
        import torch
        try:
            knn(torch.rand(100, 3), 4)
        except ValueError as e:
            print("ValueError:", e)
    """, env={"SPLATKIT_CPU_THREADS": "abc"})
    assert "ValueError: SPLATKIT_CPU_THREADS" in r.stdout, (r.stdout, r.stderr[-2000:])


# ------------------------------------------------------------------------------------------------
# degenerate Gaussians: culled with zero gradients, or rendered; never INT_MIN radii or NaN


def _one(scale=None, quat=None, n_extra=8):
    """A few ordinary Gaussians plus one degenerate one (index 0), all requiring grad."""
    means, quats, scales, opac, colors, vm, K = _scene(n_extra + 1)
    if scale is not None:
        scales[0] = torch.as_tensor(scale, dtype=torch.float32)
    if quat is not None:
        quats[0] = torch.as_tensor(quat, dtype=torch.float32)
    leaves = [t.clone().requires_grad_() for t in (means, quats, scales, opac, colors)]
    return leaves, vm, K


@pytest.mark.parametrize("packed", [False, True])
@pytest.mark.parametrize("case", ["zero quat", "scale 1e8", "scale 1e10", "scale 1e20", "flat 1e10"])
def test_degenerate_gaussians_have_valid_radii_and_finite_gradients(case, packed):
    scale = {"scale 1e8": 1e8, "scale 1e10": 1e10, "scale 1e20": 1e20, "flat 1e10": (1e10, 1e-3, 1e-3)}.get(case)
    leaves, vm, K = _one(scale=scale, quat=(0.0, 0.0, 0.0, 0.0) if case == "zero quat" else None)
    render, alpha, meta = rasterization(*leaves, vm, K, 64, 64, packed=packed, render_mode="RGB+ED")
    radii = meta["radii"]
    assert int(radii.min()) >= 0
    (render.sum() + alpha.sum()).backward()
    for t in leaves:
        assert torch.isfinite(t.grad).all()
    assert torch.isfinite(render).all() and torch.isfinite(meta["conics"]).all()
    # the same entries are visible to the low-level projection as to rasterization
    ffp = fully_fused_projection(*(t.detach() for t in leaves[:1]), None, leaves[1].detach(), leaves[2].detach(), vm, K,
                                 64, 64, packed=True, opacities=leaves[3].detach())
    if packed:
        assert torch.equal(ffp[1], meta["camera_ids"]) and torch.equal(ffp[2], meta["gaussian_ids"])
    else:
        vis = (meta["radii"] > 0).all(-1)
        assert torch.equal(ffp[2], vis.nonzero()[:, 1])
    culled = case != "scale 1e8"  # a 2D covariance that overflows float32, or NaN, is culled
    g0 = torch.cat([leaves[0].grad[0], leaves[1].grad[0], leaves[2].grad[0]])
    if culled:
        vis0 = (meta["gaussian_ids"] == 0).any() if packed else bool((meta["radii"][0, 0] > 0).all())
        assert not vis0 and torch.all(g0 == 0)


def test_gaussian_covering_the_image_is_rendered_as_the_reference():
    import reference

    leaves, vm, K = _one(scale=1e8, n_extra=0)
    render, alpha, meta = rasterization(*leaves, vm, K, 64, 64, packed=False)
    assert int(meta["radii"].min()) == 2**30  # clamped, not overflowed
    ref_r, ref_a, _ = reference.render(*(t.detach() for t in leaves), vm, K, 64, 64)
    torch.testing.assert_close(alpha.double(), ref_a, atol=1e-5, rtol=0)
    torch.testing.assert_close(render.double(), ref_r, atol=1e-5, rtol=0)
    assert float(alpha.detach().min()) > 0.5 * float(leaves[3][0].detach())


# ------------------------------------------------------------------------------------------------
# scalar arguments and autograd misuse


def test_scalar_arguments_are_checked_and_numpy_ints_accepted():
    means, quats, scales, opac, colors, vm, K = _scene()
    args = (means, quats, scales, opac, colors, vm, K)
    ref_img, _, _ = rasterization(*args, 64, 64)
    img, _, _ = rasterization(*args, np.int64(64), torch.tensor(64))
    assert torch.equal(img, ref_img)
    for kw, name in ((dict(near_plane="a"), "near_plane"), (dict(eps2d=float("nan")), "eps2d"),
                     (dict(eps2d=-1.0), "eps2d"), (dict(radius_clip=-2.0), "radius_clip"),
                     (dict(near_plane=2.0, far_plane=1.0), "far_plane"), (dict(tile_size=16.5), "tile_size"),
                     (dict(tile_size=0), "tile_size"), (dict(channel_chunk=True), "channel_chunk")):
        with pytest.raises(ValueError, match=f"^{name}"):
            rasterization(*args, 64, 64, **kw)
    _, _, meta = rasterization(*args, 64, 64, packed=False)
    for kw, name in ((dict(tile_size=0), "tile_size"), (dict(tile_width=0), "tile_width"),
                     (dict(tile_height=-1), "tile_height")):
        full = dict(tile_size=16, tile_width=4, tile_height=4)
        full.update(kw)
        with pytest.raises(ValueError, match=f"^{name}"):
            isect_tiles(meta["means2d"], meta["radii"], meta["depths"], **full)
    with pytest.raises(ValueError, match="^n_images"):
        isect_offset_encode(meta["isect_ids"], 0, 4, 4)
    with pytest.raises(ValueError, match="^colors"):
        rasterize_to_pixels(meta["means2d"], meta["conics"], torch.zeros(1, means.shape[0], 0), meta["opacities"],
                            64, 64, 16, meta["isect_offsets"], meta["flatten_ids"])


def test_double_backward_raises_instead_of_returning_constants():
    means, quats, scales, opac, colors, vm, K = _scene()
    m = means.clone().requires_grad_()
    img, _, _ = rasterization(m, quats, scales, opac, colors, vm, K, 64, 64)
    with pytest.raises(RuntimeError, match="double backward"):
        torch.autograd.grad(img.sum(), m, create_graph=True)
    img, _, _ = rasterization(m, quats, scales, opac, colors, vm, K, 64, 64)
    (g,) = torch.autograd.grad(img.sum(), m)  # a plain backward still works
    assert torch.isfinite(g).all() and g.abs().sum() > 0
