"""2D Gaussian splatting (surfels): projection, compositing and ``rasterization_2dgs`` against the
float64 reference of ``reference_2dgs.py`` (forward values, autograd gradients) and finite
differences."""

from __future__ import annotations

import math

import pytest
import torch

from conftest import look_at, random_scene, to
import reference_2dgs as ref
from splatkit.rendering_2dgs import (accumulate_2dgs, depth_to_normal, fully_fused_projection_2dgs, rasterization_2dgs,
                                     rasterize_to_indices_in_range_2dgs, rasterize_to_pixels_2dgs)
from splatkit.tiles import isect_offset_encode, isect_tiles

W, H = 32, 24
DIFF = ("means", "quats", "scales", "opacities", "colors", "viewmats")


def _scene(seed, n=40, cameras=2, **kw):
    return random_scene(seed, n=n, cameras=cameras, width=W, height=H, **kw)


def _double(sc):
    return {k: (v.double() if isinstance(v, torch.Tensor) else v) for k, v in sc.items()}


def _weights(shape, seed):
    return torch.rand(shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) - 0.3


def _loss(outs, seed=1):
    return sum((o.double().cpu() * _weights(o.shape, seed + i)).sum() for i, o in enumerate(outs) if o is not None)


def _grads(fn, inputs, names):
    leaves = {k: (v.detach().clone().requires_grad_(True) if k in names else v) for k, v in inputs.items()}
    _loss(fn(leaves)).backward()
    return {k: leaves[k].grad.detach().cpu().double() for k in names}


def _assert_close_grads(ours, want, tol=2e-4):
    for k in want:
        assert ours[k] is not None, k
        err = (ours[k] - want[k]).norm().item() / max(want[k].norm().item(), 1e-12)
        assert err < tol, (k, err)


def _proj_args(sc):
    return [sc[k] for k in ("means", "quats", "scales", "viewmats", "Ks")]


# --------------------------------------------------------------------------------------------
# projection
# --------------------------------------------------------------------------------------------


def test_projection_forward(device):
    sc = _scene(0, n=60)
    radii, m2, dep, rts, nrm = fully_fused_projection_2dgs(*_proj_args(to(sc, device)), W, H)
    pr = ref.project_2dgs(*_proj_args(_double(sc)), W, H)
    v = pr["valid"]
    assert 10 < int(v.sum()) < v.numel()  # some culled, many kept
    assert torch.equal(radii.cpu().long(), pr["radii"])
    for ours, want in ((m2, pr["means2d"]), (dep, pr["depths"]), (rts, pr["ray_transforms"]), (nrm, pr["normals"])):
        want = want * v.reshape(v.shape + (1,) * (want.dim() - 2))  # culled entries are zeros
        assert torch.allclose(ours.cpu().double(), want, rtol=1e-5, atol=1e-4)
    # the normals face the camera: n . p < 0 for the centre p in camera coordinates
    p = (sc["viewmats"][:, None, :3, :3] @ sc["means"][None, :, :, None])[..., 0] + sc["viewmats"][:, None, :3, 3]
    assert bool(((nrm.cpu() * p).sum(-1)[v] < 0).all())


def test_projection_culling_and_clip(device):
    sc = _scene(1, n=60)
    near, far, clip = 2.2, 3.0, 3.0
    radii = fully_fused_projection_2dgs(*_proj_args(to(sc, device)), W, H, near_plane=near, far_plane=far,
                                        radius_clip=clip)[0]
    pr = ref.project_2dgs(*_proj_args(_double(sc)), W, H, near_plane=near, far_plane=far, radius_clip=clip)
    assert torch.equal(radii.cpu().long(), pr["radii"])
    assert 0 < int(pr["valid"].sum()) < int(ref.project_2dgs(*_proj_args(_double(sc)), W, H)["valid"].sum())


@pytest.mark.parametrize("need_viewmats", [True, False])
def test_projection_gradients(device, need_viewmats):
    sc = _scene(2, n=50)
    names = ("means", "quats", "scales") + (("viewmats",) if need_viewmats else ())
    keys = ("means", "quats", "scales", "viewmats", "Ks")

    def ours(d):
        radii, m2, dep, rts, nrm = fully_fused_projection_2dgs(*(d[k] for k in keys), W, H)
        return m2, dep, rts, nrm

    def want(d):
        pr = ref.project_2dgs(*(d[k] for k in keys), W, H)
        v = pr["valid"]
        return tuple(pr[k] * v.reshape(v.shape + (1,) * (pr[k].dim() - 2))
                     for k in ("means2d", "depths", "ray_transforms", "normals"))

    g_ours = _grads(ours, to(sc, device), names)
    g_want = _grads(want, _double(sc), names)
    _assert_close_grads(g_ours, g_want)
    assert g_ours["scales"][:, 2].abs().max() == 0  # the surfel's third axis has no extent


def test_projection_packed_and_batched(device):
    sc = _scene(3, n=30)
    args = _proj_args(sc)
    batched = [torch.stack([a, a.flip(0) if i == 0 else a]) for i, a in enumerate(args)]  # B = 2, different means
    b, c, g, radii, m2, dep, rts, nrm = fully_fused_projection_2dgs(*(to_dev(a, device) for a in batched), W, H,
                                                                    packed=True)
    dense = fully_fused_projection_2dgs(*(to_dev(a, device) for a in batched), W, H)
    for bb in range(2):
        single = fully_fused_projection_2dgs(*(to_dev(a[bb], device) for a in batched), W, H)
        for x, y in zip(single, dense):
            assert torch.equal(x, y[bb])
    vis = (dense[0] > 0).all(-1)
    assert torch.equal(torch.stack([b, c, g], -1), torch.nonzero(vis))
    for packed, full in zip((radii, m2, dep, rts, nrm), dense):
        assert torch.equal(packed, full[vis])


def test_packed_projection_backward_equals_the_dense_one(monkeypatch):
    """Two-pass packed projection over enough entries for several CPU pieces: the same values
    as the dense projection's visible entries, and the gradients of the dense projection under
    the same upstream gradients (zero at culled entries) bitwise: one backward kernel serves both."""
    monkeypatch.setenv("SPLATKIT_CPU_THREADS", "3")
    sc = _scene(2, n=6000)
    args = [a.clone().requires_grad_(a.is_floating_point()) for a in _proj_args(sc)]
    b, c, g, radii, *outs = fully_fused_projection_2dgs(*args, W, H, packed=True)
    dense = fully_fused_projection_2dgs(*args, W, H)
    vis = (dense[0] > 0).all(-1)
    assert 1000 < int(vis.sum()) < vis.numel()
    gen = torch.Generator().manual_seed(3)
    ws = [torch.randn(o.shape, generator=gen) for o in outs]
    grads_packed = torch.autograd.grad(sum((o * w).sum() for o, w in zip(outs, ws)), args[:4])
    wd = []
    for o, w in zip(dense[1:], ws):
        full = torch.zeros(o.shape)
        full[vis] = w
        wd.append(full)
    grads_dense = torch.autograd.grad(sum((o * w).sum() for o, w in zip(dense[1:], wd)), args[:4])
    for x, y in zip(grads_packed, grads_dense):
        assert torch.equal(x, y)
    assert not b.any() and torch.equal(torch.stack([c, g], -1), torch.nonzero(vis))


def test_sparse_grad_2dgs():
    """gsplat's sparse_grad on the packed 2DGS projection and rasterization: sparse COO gradients
    of means, quats and scales over the visible surfels, equal to the dense ones."""
    sc = _scene(4, n=300)
    args = [a.clone().requires_grad_(a.is_floating_point()) for a in _proj_args(sc)]
    out = fully_fused_projection_2dgs(*args, W, H, packed=True, sparse_grad=True)
    loss = sum((o * _weights(o.shape, 9 + i).float()).sum() for i, o in enumerate(out[4:]))
    loss.backward()
    visible = torch.unique(out[2])
    assert 0 < visible.numel() < 300
    dense_args = [a.detach().clone().requires_grad_(a.is_floating_point()) for a in _proj_args(sc)]
    out_d = fully_fused_projection_2dgs(*dense_args, W, H, packed=True)
    sum((o * _weights(o.shape, 9 + i).float()).sum() for i, o in enumerate(out_d[4:])).backward()
    for a, d in zip(args[:3], dense_args[:3]):
        assert a.grad.is_sparse and torch.equal(a.grad.coalesce().indices()[0], visible)
        assert torch.equal(a.grad.to_dense(), d.grad)
    names = ("means", "quats", "scales", "opacities", "colors")
    want = _grads(lambda x: rasterization_2dgs(**x, packed=True)[:2], sc, names)
    leaves = {k: (v.detach().clone().requires_grad_(True) if k in names else v) for k, v in sc.items()}
    _loss(rasterization_2dgs(**leaves, packed=True, sparse_grad=True)[:2]).backward()
    for k in names:
        g = leaves[k].grad
        assert g.is_sparse == (k in ("means", "quats", "scales")), k
        assert torch.equal(g.to_dense().double() if g.is_sparse else g.double(), want[k]), k
    with pytest.raises(ValueError, match="sparse_grad: needs packed=True"):
        fully_fused_projection_2dgs(*_proj_args(sc), W, H, packed=False, sparse_grad=True)
    with pytest.raises(ValueError, match="sparse_grad: needs packed=True"):
        rasterization_2dgs(**sc, packed=False, sparse_grad=True)


def to_dev(t, device):
    return t.to(device)


# --------------------------------------------------------------------------------------------
# rasterize_to_pixels_2dgs
# --------------------------------------------------------------------------------------------


def _projected(sc, device, tile_size=8, channels=4):
    radii, m2, dep, rts, nrm = fully_fused_projection_2dgs(*_proj_args(to(sc, device)), W, H)
    C, N = radii.shape[:2]
    tw, th = math.ceil(W / tile_size), math.ceil(H / tile_size)
    _, isect_ids, flatten_ids = isect_tiles(m2, radii, dep, tile_size, tw, th)
    offsets = isect_offset_encode(isect_ids, C, tw, th)
    g = torch.Generator().manual_seed(5)
    colors = torch.rand(C, N, channels, generator=g)
    colors[..., -1] = dep.cpu() + torch.rand(C, N, generator=g)  # a depth-like last channel
    opac = sc["opacities"][None].expand(C, N).contiguous()
    return dict(radii=radii, means2d=m2, depths=dep, ray_transforms=rts, normals=nrm, colors=colors.to(device),
                opacities=opac.to(device), offsets=offsets, flatten_ids=flatten_ids, tile_size=tile_size)


@pytest.mark.parametrize("background,channels", [(False, 4), (True, 4), (True, 5), (False, 40)])
def test_rasterize_to_pixels_2dgs(device, background, channels):
    """Colour widths: 4 and 5 (padded to 8) run register variants, 40 the unbounded one."""
    sc = _scene(4, n=50)
    p = _projected(sc, device, channels=channels)
    C = p["radii"].shape[0]
    bg = torch.rand(C, channels, generator=torch.Generator().manual_seed(9)).to(device) if background else None
    names = ("means2d", "ray_transforms", "colors", "opacities", "normals", "densify")

    def ours(d):
        return rasterize_to_pixels_2dgs(d["means2d"], d["ray_transforms"], d["colors"], d["opacities"], d["normals"],
                                        d["densify"], W, H, p["tile_size"], p["offsets"], p["flatten_ids"],
                                        backgrounds=bg)

    def want(d):
        out = ref.rasterize_2dgs(d["means2d"], d["ray_transforms"], d["colors"], d["opacities"], d["normals"],
                                 p["radii"].cpu(), p["depths"].cpu(), W, H, p["tile_size"],
                                 None if bg is None else bg.cpu().double())
        return out["colors"], out["alphas"], out["normals"], out["distort"], out["median"]

    inputs = {k: p[k] for k in names if k != "densify"}
    inputs["densify"] = torch.zeros_like(p["means2d"])
    got = ours(inputs)
    exp = want({k: v.detach().cpu().double() for k, v in inputs.items()})
    for a, b in zip(got, exp):
        assert a.shape == b.shape
        assert torch.allclose(a.cpu().double(), b, rtol=1e-4, atol=2e-5), (a.cpu().double() - b).abs().max()
    assert float(exp[1].max()) > 0.5 and float(exp[3].abs().max()) > 1e-3  # opaque pixels, some distortion

    g_ours = _grads(ours, inputs, names)
    g_want = _grads(want, {k: v.detach().cpu().double() for k, v in inputs.items()}, names[:-1])
    _assert_close_grads(g_ours, g_want)
    # gsplat's densification signal: d loss / d (T02, T12) times the depth T22
    rts = p["ray_transforms"].cpu().double()
    dens = torch.stack([g_want["ray_transforms"][..., 0, 2], g_want["ray_transforms"][..., 1, 2]], -1) * rts[..., 2, 2, None]
    _assert_close_grads({"densify": g_ours["densify"]}, {"densify": dens})
    assert g_ours["densify"].abs().max() > 0


def test_rasterize_masks_and_absgrad(device):
    sc = _scene(5, n=50)
    p = _projected(sc, device)
    C = p["radii"].shape[0]
    masks = torch.ones(p["offsets"].shape, dtype=torch.bool)
    masks[:, 1, 1:3] = False
    masks = masks.to(device)
    m2 = p["means2d"].clone().requires_grad_(True)
    args = (p["ray_transforms"], p["colors"], p["opacities"], p["normals"], torch.zeros_like(m2), W, H, p["tile_size"],
            p["offsets"], p["flatten_ids"])
    img, alpha, nrm, dist, med = rasterize_to_pixels_2dgs(m2, *args, masks=masks, absgrad=True)
    full = rasterize_to_pixels_2dgs(p["means2d"], *args)
    ts = p["tile_size"]
    off = torch.zeros(C, H, W, dtype=torch.bool)
    off[:, ts:2 * ts, ts:3 * ts] = True
    for a, b in zip((img, alpha, nrm, dist, med), full):
        assert torch.equal(a.cpu()[~off], b.cpu()[~off])
        assert a.cpu()[off].abs().max() == 0
    _loss((img, alpha, nrm, dist, med)).backward()
    # absgrad sums |d loss / d means2d| over pixels: at least the plain gradient's magnitude
    assert m2.absgrad.shape == m2.shape
    assert bool((m2.absgrad >= m2.grad.abs() - 1e-6).all()) and float(m2.absgrad.max()) > 0


def test_indices_and_accumulate(device):
    """The pairs rasterize_to_indices_in_range_2dgs lists, composited by accumulate_2dgs, give
    rasterize_to_pixels_2dgs' images and gradients; walking the batches in steps (gsplat's
    iterative scheme) lists the same pairs."""
    sc = _scene(14, n=60)
    p = _projected(sc, device, tile_size=4)  # small tiles: lists of several batches
    C = p["radii"].shape[0]
    ones = torch.ones(C, H, W, device=device)
    args = (p["means2d"], p["ray_transforms"], p["opacities"], W, H, p["tile_size"], p["offsets"], p["flatten_ids"])
    gids, pids, iids = rasterize_to_indices_in_range_2dgs(0, 1e10, ones, *args)
    assert gids.numel() > 0
    names = ("means2d", "ray_transforms", "colors", "opacities", "normals")
    inputs = {k: p[k] for k in names}

    def acc(d):
        return accumulate_2dgs(d["means2d"], d["ray_transforms"], d["opacities"], d["colors"], d["normals"], gids, pids,
                               iids, W, H)

    def full(d):
        return rasterize_to_pixels_2dgs(d["means2d"], d["ray_transforms"], d["colors"], d["opacities"], d["normals"],
                                        torch.zeros_like(d["means2d"]), W, H, p["tile_size"], p["offsets"],
                                        p["flatten_ids"])[:3]

    for a, b in zip(acc(inputs), full(inputs)):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-5)
    _assert_close_grads(_grads(acc, inputs, names), _grads(full, inputs, names), tol=1e-4)
    # in steps of one batch, each from the transmittance left by the earlier ones
    alphas = torch.zeros(C, H, W, device=device)
    found = []
    for step in range(0, 40):
        g_, p_, i_ = rasterize_to_indices_in_range_2dgs(step, step + 1, 1.0 - alphas, *args)
        if g_.numel() == 0:
            continue
        found.append(torch.stack([i_, p_, g_], -1))
        _, a_, _ = accumulate_2dgs(p["means2d"], p["ray_transforms"], p["opacities"], p["colors"], p["normals"], g_, p_,
                                   i_, W, H)
        alphas = 1.0 - (1.0 - alphas) * (1.0 - a_[..., 0])
    steps = torch.cat(found)
    one = torch.stack([iids, pids, gids], -1)
    key = lambda t: t[:, 0] * (H * W) + t[:, 1]  # noqa: E731 - pixel order; the per-pixel depth order is kept
    assert torch.equal(steps[torch.sort(key(steps), stable=True).indices], one)


# --------------------------------------------------------------------------------------------
# rasterization_2dgs
# --------------------------------------------------------------------------------------------


def _render_outputs(out):
    img, alphas, normals, surf, distort, median, _ = out
    return img, alphas, normals, surf, distort, median


@pytest.mark.parametrize("render_mode", ["RGB", "D", "ED", "RGB+D", "RGB+ED"])
def test_rasterization_2dgs_modes(device, render_mode):
    sc = _scene(6, n=40)
    ours = rasterization_2dgs(**to(sc, device), render_mode=render_mode, distloss=render_mode != "RGB")
    want = ref.render_2dgs(**_double(sc), render_mode=render_mode)
    for name, a, b in zip(("colors", "alphas", "normals", "surf", "distort", "median"), _render_outputs(ours), want):
        if b is None:
            assert a is None, name
            continue
        a = a.cpu().double()
        assert a.shape == b.shape, name
        if name == "surf":  # normals of a differentiated depth map: float32 depth noise over one-pixel steps
            close = torch.isclose(a, b, rtol=1e-3, atol=1e-3).all(-1)
            assert close.float().mean() > 0.97, name
        else:
            assert torch.allclose(a, b, rtol=1e-4, atol=5e-5), (name, (a - b).abs().max())
    meta = ours[-1]
    for k in ("camera_ids", "gaussian_ids", "radii", "means2d", "depths", "ray_transforms", "opacities", "normals",
              "tile_width", "tile_height", "tiles_per_gauss", "isect_ids", "flatten_ids", "isect_offsets", "width",
              "height", "tile_size", "n_cameras", "render_distort", "gradient_2dgs"):
        assert k in meta, k


@pytest.mark.parametrize("render_mode", ["RGB", "RGB+ED", "D"])
def test_rasterization_2dgs_gradients(device, render_mode):
    sc = _scene(7, n=40)
    names = DIFF if "RGB" in render_mode else tuple(k for k in DIFF if k != "colors")

    def drop_surf(out):  # surf normals: normalising near-zero crosses (empty pixels) is ill-conditioned
        img, alphas, normals, _, distort, median = out[:6]
        return img, alphas, normals, distort, median

    g_ours = _grads(lambda d: drop_surf(rasterization_2dgs(**d, render_mode=render_mode)), to(sc, device), names)
    g_want = _grads(lambda d: drop_surf(ref.render_2dgs(**d, render_mode=render_mode)), _double(sc), names)
    _assert_close_grads(g_ours, g_want)


def test_rasterization_2dgs_sh_background_packed(device):
    sc = _scene(8, n=40)
    g = torch.Generator().manual_seed(3)
    sc["colors"] = torch.randn(40, 9, 3, generator=g) * 0.5
    sc["backgrounds"] = torch.rand(2, 3, generator=g)
    names = DIFF
    kw = dict(sh_degree=2, render_mode="RGB+D")

    def drop_surf(out):
        return tuple(o for i, o in enumerate(out[:6]) if i != 3)

    want = ref.render_2dgs(**_double(sc), **kw)
    g_want = _grads(lambda d: drop_surf(ref.render_2dgs(**d, **kw)), _double(sc), names)
    for packed in (False, True):
        out = rasterization_2dgs(**to(sc, device), packed=packed, **kw)
        for a, b in zip(drop_surf(out), drop_surf(want)):
            assert torch.allclose(a.cpu().double(), b, rtol=1e-4, atol=5e-5)
        _assert_close_grads(_grads(lambda d: drop_surf(rasterization_2dgs(**d, packed=packed, **kw)), to(sc, device),
                                   names), g_want)
    meta = rasterization_2dgs(**to(sc, device), packed=True, **kw)[-1]
    assert meta["camera_ids"].shape == meta["gaussian_ids"].shape == meta["means2d"].shape[:1]


def test_rasterization_2dgs_batched_and_densify(device):
    a, b = _scene(9, n=30), _scene(10, n=30)
    batched = {k: torch.stack([a[k], b[k]]) if isinstance(a[k], torch.Tensor) else a[k] for k in a}
    out = rasterization_2dgs(**to(batched, device), render_mode="RGB+D")
    for i, single in enumerate((a, b)):
        one = rasterization_2dgs(**to(single, device), render_mode="RGB+D")
        for x, y in zip(out[:6], one[:6]):
            if x is not None:
                assert torch.allclose(x[i], y, atol=1e-6)
    # meta["gradient_2dgs"] collects the densification gradient, as gsplat's strategies read it
    sc = to(a, device)
    sc["means"] = sc["means"].clone().requires_grad_(True)
    img, alphas, *_, meta = rasterization_2dgs(**sc, absgrad=True)
    _loss((img, alphas)).backward()
    grad = meta["gradient_2dgs"].grad
    assert grad is not None and grad.shape == meta["means2d"].shape and float(grad.abs().max()) > 0
    assert grad[(meta["radii"] == 0).all(-1)].abs().max() == 0
    absgrad = meta["means2d"].absgrad
    assert absgrad.shape == meta["means2d"].shape and float(absgrad.max()) > 0 and float(absgrad.min()) >= 0


def test_reference_gradients_match_finite_differences():
    """The reference itself: float64 autograd equals central differences along random directions
    of all inputs at once, on a smooth scene."""
    sc = _double(random_scene(11, n=10, cameras=1, width=20, height=16, awkward=False))
    sc["scales"] = sc["scales"] * 3
    keys = ("means", "quats", "scales", "opacities", "colors", "viewmats")

    def loss(d):
        out = ref.render_2dgs(**d, render_mode="RGB+ED")
        return _loss((out[0], out[1], out[2], out[4], out[5]))

    leaves = {**sc, **{k: sc[k].clone().requires_grad_(True) for k in keys}}
    loss(leaves).backward()
    g = torch.Generator().manual_seed(4)
    for _ in range(3):
        dirs = {k: torch.randn(sc[k].shape, generator=g, dtype=torch.float64) for k in keys}
        want = sum((leaves[k].grad * dirs[k]).sum() for k in keys).item()
        eps = 1e-6
        fd = (loss({**sc, **{k: sc[k] + eps * dirs[k] for k in keys}}).item()
              - loss({**sc, **{k: sc[k] - eps * dirs[k] for k in keys}}).item()) / (2 * eps)
        assert abs(fd - want) <= 1e-5 * abs(want) + 1e-6, (fd, want)


def test_finite_difference_spot_check(device):
    """Our float32 gradients against float64 central differences of the reference, a few coordinates."""
    sc = random_scene(12, n=12, cameras=1, width=20, height=16, awkward=False)
    sc["scales"] = sc["scales"] * 3
    names = ("means", "quats", "scales", "opacities")
    g = _grads(lambda d: _render_outputs(rasterization_2dgs(**d, render_mode="RGB+D"))[:3], to(sc, device), names)
    base = _double(sc)

    def loss(d):
        return _loss(_render_outputs(ref.render_2dgs(**d, render_mode="RGB+D"))[:3]).item()

    for k in names:
        flat = g[k].reshape(-1)
        for idx in torch.topk(flat.abs(), 2).indices.tolist():
            eps = 1e-6
            plus, minus = {**base}, {**base}
            plus[k] = base[k].clone().reshape(-1)
            minus[k] = base[k].clone().reshape(-1)
            plus[k][idx] += eps
            minus[k][idx] -= eps
            plus[k], minus[k] = plus[k].reshape(base[k].shape), minus[k].reshape(base[k].shape)
            fd = (loss(plus) - loss(minus)) / (2 * eps)
            assert abs(fd - flat[idx].item()) <= 1e-3 * abs(fd) + 1e-4, (k, idx, fd, flat[idx].item())


def test_depth_to_normal_plane():
    """A tilted plane's depth map gives its normal (sign: the cross of the down and right
    differences) everywhere but the border, for any camera pose."""
    c2w = torch.linalg.inv(look_at((1.0, -2.0, 1.5)).float())
    K = torch.tensor([[30.0, 0, 16], [0, 32.0, 12], [0, 0, 1]])
    n_cam = torch.nn.functional.normalize(torch.tensor([0.3, -0.2, -1.0]), dim=0)  # plane n . x = -2 in camera space
    ys, xs = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    rays = torch.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], torch.ones_like(xs)], -1)
    depth = (-2.0 / (rays @ n_cam))[None, ..., None]
    normals = depth_to_normal(depth, c2w[None], K[None])[0]
    # (down x right) = -z in camera axes: the side that faces the camera, which n_cam is
    want = c2w[:3, :3] @ n_cam
    assert torch.allclose(normals[1:-1, 1:-1], want.expand(H - 2, W - 2, 3), atol=1e-4)
    assert normals[0].abs().max() == 0 and normals[:, -1].abs().max() == 0


def test_bad_inputs():
    sc = _scene(13, n=10)
    with pytest.raises(ValueError, match="render_mode"):
        rasterization_2dgs(**sc, render_mode="X")
    with pytest.raises(ValueError, match="depth_mode"):
        rasterization_2dgs(**sc, depth_mode="mean")
    with pytest.raises(ValueError, match="distloss"):
        rasterization_2dgs(**sc, distloss=True)
    with pytest.raises(ValueError, match="quats"):
        rasterization_2dgs(**{**sc, "quats": sc["quats"][:, :3]})
    with pytest.raises(ValueError, match="means"):
        fully_fused_projection_2dgs(sc["means"].clone().fill_(float("nan")), sc["quats"], sc["scales"], sc["viewmats"],
                                    sc["Ks"], W, H)


@pytest.mark.parametrize("packed", [False, True])
@pytest.mark.parametrize("name", ["means", "quats", "scales", "opacities", "colors", "viewmats", "Ks", "backgrounds"])
def test_non_finite_inputs_are_named(name, packed):
    """One NaN or infinity in any input of rasterization_2dgs gives a ValueError naming it (the
    check is read back with the intersection count: one host read)."""
    sc = {**_scene(14, n=30), "backgrounds": torch.rand(2, 3)}
    bad = sc[name].clone()
    bad.view(-1)[1] = float("nan") if name != "Ks" else float("inf")
    with pytest.raises(ValueError, match=f"^{name}: contains NaN or infinite values"):
        rasterization_2dgs(**{**sc, name: bad}, packed=packed)


def test_renders_past_int32_indexing_are_refused():
    """The 2DGS kernels index flat buffers with int32 too: a render whose per-pixel outputs (at
    least the 3 channels of the normals) would exceed 2^31 - 1 values is refused before the
    projection runs, naming the argument; the low-level compositing checks what it would write."""
    sc = random_scene(41, n=20, cameras=2, width=W, height=H)
    with pytest.raises(ValueError, match=r"^width, height: 2 images x 24000 x 24000 x 3 channels = 3456000000"):
        rasterization_2dgs(**{**sc, "width": 24000, "height": 24000, "colors": sc["colors"][..., :1]})
    with pytest.raises(ValueError, match=r"^width, height: 2 images x 24000 x 24000 x 4 channels"):
        rasterization_2dgs(**{**sc, "width": 24000, "height": 24000}, render_mode="RGB+D")
    offsets = torch.zeros(2, 1500, 1500, dtype=torch.int32)
    with pytest.raises(ValueError, match=r"^width, height: 2 images x 24000 x 24000 x 3 channels"):
        rasterize_to_pixels_2dgs(torch.rand(2, 20, 2), torch.rand(2, 20, 3, 3), torch.rand(2, 20, 1),
                                 torch.rand(2, 20), torch.rand(2, 20, 3), torch.zeros(2, 20, 2), 24000, 24000, 16,
                                 offsets, torch.zeros(0, dtype=torch.int32))
