"""Backward rasterizer: hand-written adjoints against float64 autograd through ``reference.py``."""

from __future__ import annotations

import pytest
import torch

import splatkit
from conftest import eager_and_compiled, look_at, random_scene, to
import reference as ref

DIFF = ("means", "quats", "scales", "opacities", "colors", "viewmats")


def _weights(shape, seed):
    return torch.rand(shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) - 0.3


def _grads(fn, inputs: dict, names, w_img, w_alpha):
    leaves = {k: (v.detach().clone().requires_grad_(True) if k in names and v is not None else v) for k, v in inputs.items()}
    img, alpha = fn(leaves)[:2]
    loss = (img.double() * w_img.to(img.device)).sum() + (alpha.double() * w_alpha.to(img.device)).sum()
    loss.backward()
    return {k: leaves[k].grad.detach().cpu().double() for k in names}


def _assert_grads_match(ours, want, tol=1e-4):
    worst = {}
    num = den = 0.0
    for k in want:
        assert ours[k] is not None, k
        err = (ours[k] - want[k]).norm().item()
        scale = want[k].norm().item()
        worst[k] = err / max(scale, 1e-12)
        num, den = num + err**2, den + scale**2
        assert worst[k] < 10 * tol, (k, worst)  # per tensor
    assert (num / den) ** 0.5 < tol, worst  # aggregate


def _check(sc, device, names=DIFF, packed=True, **kw):
    W, H = sc["width"], sc["height"]
    img, _, _ = ref.render(**sc, **kw)
    w_img = _weights(img.shape, 1)
    w_alpha = _weights((img.shape[0], H, W, 1), 2)
    ours = _grads(lambda d: splatkit.rasterization(**d, packed=packed, **kw), to(sc, device), names, w_img, w_alpha)
    want = _grads(lambda d: ref.render(**d, **kw), {k: (v.double() if isinstance(v, torch.Tensor) else v) for k, v in sc.items()},
                  names, w_img, w_alpha)
    _assert_grads_match(ours, want)


def test_reference_gradients_match_finite_differences():
    """The reference itself: float64 autograd equals central differences on a small smooth scene."""
    sc = random_scene(3, n=12, cameras=1, width=24, height=16, awkward=False)
    base = {k: (v.double() if isinstance(v, torch.Tensor) else v) for k, v in sc.items()}
    base["scales"] = base["scales"] * 3

    def f(means, quats, scales, opacities, colors, viewmats):
        img, alpha, _ = ref.render(means, quats, scales, opacities, colors, viewmats, base["Ks"], 24, 16,
                                   render_mode="RGB+ED")
        return img, alpha

    args = tuple(base[k].clone().requires_grad_(True) for k in DIFF)
    assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("render_mode", ["RGB", "D", "ED", "RGB+D", "RGB+ED"])
@pytest.mark.parametrize("packed", [True, False])
def test_gradients_all_render_modes(device, render_mode, packed):
    sc = random_scene(100, n=120, cameras=2, channels=3)
    names = DIFF if "RGB" in render_mode else tuple(k for k in DIFF if k != "colors")
    _check(sc, device, names=names, render_mode=render_mode, packed=packed)


@pytest.mark.parametrize("channels,cameras", [(32, 1), (129, 3)])
def test_gradients_wide_features(device, channels, cameras):
    sc = random_scene(110 + channels, n=100, cameras=cameras, channels=channels, per_camera_colors=cameras == 3)
    _check(sc, device, render_mode="RGB+ED", packed=channels == 32)


@pytest.mark.parametrize("packed", [True, False])
def test_gradients_antialiased_with_backgrounds(device, packed):
    sc = random_scene(120, n=120, cameras=3, channels=3)
    sc["backgrounds"] = torch.rand(3, 3, generator=torch.Generator().manual_seed(3))
    _check(sc, device, names=DIFF + ("backgrounds",), rasterize_mode="antialiased", packed=packed)


@pytest.mark.parametrize("degree", [3, 4])
def test_gradients_sh_colors(device, degree):
    sc = random_scene(130, n=100, cameras=2)
    sc["colors"] = torch.randn(100, (degree + 1) ** 2, 3, generator=torch.Generator().manual_seed(4)) * 0.3
    _check(sc, device, sh_degree=degree)


def test_gradients_covars_input(device):
    """Like gsplat, only the upper triangle of ``covars`` is read; compare symmetrised gradients."""
    sc = random_scene(140, n=100, cameras=2)
    cov, _ = ref.covar_preci(sc["quats"].double(), sc["scales"].double())
    sc = {**sc, "quats": None, "scales": None, "covars": cov.float()}
    w, wa = _weights((2, 48, 64, 3), 1), _weights((2, 48, 64, 1), 2)
    names = ("means", "covars", "opacities", "colors")
    ours = _grads(lambda d: splatkit.rasterization(**d), to(sc, device), names, w, wa)
    want = _grads(lambda d: ref.render(**d), {k: (v.double() if isinstance(v, torch.Tensor) else v) for k, v in sc.items()},
                  names, w, wa)
    sym = lambda g: g + g.transpose(-1, -2) - torch.diag_embed(torch.diagonal(g, dim1=-2, dim2=-1))
    assert (ours["covars"].tril(-1) == 0).all()
    ours["covars"], want["covars"] = sym(ours["covars"]), sym(want["covars"])
    _assert_grads_match(ours, want)


def test_low_level_gradients(device):
    """quat_scale_to_covar_preci and rasterize_to_pixels on their own, against the reference."""
    g = torch.Generator().manual_seed(9)
    q, s = torch.randn(30, 4, generator=g), torch.rand(30, 3, generator=g) + 0.2
    wc, wp_ = torch.randn(30, 3, 3, generator=g), torch.randn(30, 3, 3, generator=g)

    def loss_of(fn, q, s):
        c, p = fn(q, s)
        return (c.double() * wc.to(c.device)).sum() + (p.double() * wp_.to(c.device)).sum() * 1e-2

    qa, sa = q.clone().to(device).requires_grad_(), s.clone().to(device).requires_grad_()
    loss_of(splatkit.quat_scale_to_covar_preci, qa, sa).backward()
    qr, sr = q.double().requires_grad_(), s.double().requires_grad_()
    loss_of(ref.covar_preci, qr, sr).backward()
    _assert_grads_match({"q": qa.grad.cpu().double(), "s": sa.grad.cpu().double()}, {"q": qr.grad, "s": sr.grad})


@pytest.mark.parametrize("use_covars", [False, True])
def test_projection_gradients_with_clamped_jacobian(device, use_covars):
    """fully_fused_projection's backward on its own (means2d, depths, conics and compensations
    all weighted) against float64 autograd through the reference, on a scene where many visible
    Gaussians lie beyond gsplat's 1.3x field-of-view clamp of the Jacobian, in x and in y."""
    g = torch.Generator().manual_seed(21)
    n, W, H = 120, 64, 48
    vm = torch.stack([look_at((2.6, 0.4, 1.2)), look_at((-1.0, 2.4, 1.5))]).double()
    K = torch.tensor([[0.9 * W, 0, W / 2], [0, 0.95 * W, H / 2], [0, 0, 1]], dtype=torch.float64).expand(2, 3, 3)
    # camera-0 points at x/z and y/z in [-1.1, 1.1] (the clamp is at about 0.72 and 0.64), 2-3 m away
    z = torch.rand(n, generator=g, dtype=torch.float64) + 2.0
    xy = (torch.rand(n, 2, generator=g, dtype=torch.float64) * 2.2 - 1.1) * z[:, None]
    cam_pts = torch.cat([xy, z[:, None], torch.ones(n, 1, dtype=torch.float64)], 1)
    means = (torch.linalg.inv(vm[0]) @ cam_pts.T).T[:, :3]
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    scales = torch.rand(n, 3, generator=g, dtype=torch.float64) * 0.25 + 0.1
    opac = torch.rand(n, generator=g, dtype=torch.float64) * 0.9 + 0.05
    cov = ref.covar_preci(quats, scales)[0]
    ws = [torch.randn(shape, generator=g, dtype=torch.float64) for shape in ((2, n, 2), (2, n), (2, n, 3), (2, n))]

    def loss(m2, d, c, comp):
        return sum(((x.double().cpu() * w).sum() for x, w in zip((m2, d, c * 10.0, comp), ws)),
                   torch.zeros((), dtype=torch.float64))

    names = ("means", "covars", "viewmats") if use_covars else ("means", "quats", "scales", "viewmats")
    base = dict(means=means, quats=quats, scales=scales, covars=cov, viewmats=vm)
    ours = {k: v.float().to(device).requires_grad_(k in names) for k, v in base.items()}
    _, m2, d, c, comp = splatkit.fully_fused_projection(
        ours["means"], ours["covars"][:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]] if use_covars else None,
        None if use_covars else ours["quats"], None if use_covars else ours["scales"], ours["viewmats"],
        K.float().to(device), W, H, opacities=opac.float().to(device), calc_compensations=True)
    loss(m2, d, c, comp).backward()
    want = {k: v.clone().requires_grad_(k in names) for k, v in base.items()}
    r = ref.project(want["means"], want["quats"], want["scales"], opac, want["viewmats"], K, W, H,
                    calc_compensations=True, covars=want["covars"] if use_covars else None)
    valid = r["valid"]
    clamped_x = valid[0] & ((xy[:, 0] / z).abs() > 0.75)
    clamped_y = valid[0] & ((xy[:, 1] / z).abs() > 0.7)
    assert clamped_x.sum() >= 5 and clamped_y.sum() >= 5 and valid.sum() >= 60  # the case is really exercised
    mask = lambda x: x * valid.reshape(valid.shape + (1,) * (x.dim() - 2))
    loss(mask(r["means2d"]), mask(r["depths"]), mask(r["conics"]), mask(r["comps"])).backward()
    got = {k: ours[k].grad.cpu().double() for k in names}
    exp = {k: want[k].grad for k in names}
    if use_covars:  # the kernel reads the upper triangle: compare symmetrised gradients
        sym = lambda g: g + g.transpose(-1, -2) - torch.diag_embed(torch.diagonal(g, dim1=-2, dim2=-1))
        got["covars"], exp["covars"] = sym(got["covars"]), sym(exp["covars"])
    _assert_grads_match(got, exp)


def test_gradients_are_deterministic_on_cpu():
    sc = random_scene(150, n=200, cameras=2, channels=32)
    w = _weights((2, 48, 64, 33), 5)
    runs = [_grads(lambda d: splatkit.rasterization(**d, render_mode="RGB+ED"), sc, DIFF, w, _weights((2, 48, 64, 1), 6))
            for _ in range(2)]
    for k in DIFF:
        assert torch.equal(runs[0][k], runs[1][k]), k


@pytest.mark.parametrize("packed", [True, False])
def test_absgrad(device, packed):
    sc = to(random_scene(160, n=150, cameras=2), device)
    leaves = {k: (v.clone().requires_grad_(True) if k == "means" else v) for k, v in sc.items()}
    img, _, meta = splatkit.rasterization(**leaves, absgrad=True, packed=packed)
    meta["means2d"].retain_grad()
    # A loss on one pixel: each Gaussian's |gradient| sum over pixels is the |gradient| itself.
    img[1, 20, 30].sum().backward()
    assert meta["means2d"].absgrad.shape == meta["means2d"].shape
    torch.testing.assert_close(meta["means2d"].absgrad, meta["means2d"].grad.abs(), atol=1e-7, rtol=0)
    assert meta["means2d"].absgrad.abs().sum() > 0
    # Over many pixels the absolute sum dominates the signed one.
    img, _, meta = splatkit.rasterization(**leaves, absgrad=True, packed=packed)
    meta["means2d"].retain_grad()
    (img * torch.randn(img.shape, generator=torch.Generator().manual_seed(0)).to(device)).sum().backward()
    assert (meta["means2d"].absgrad >= meta["means2d"].grad.abs() - 1e-6).all()
    assert (meta["means2d"].absgrad > meta["means2d"].grad.abs() + 1e-6).any()


def test_sparse_grad_gives_sparse_rows_of_the_dense_gradient(device):
    """gsplat's sparse_grad (packed mode): means, quats and scales get sparse COO gradients over the
    Gaussians visible in some camera, whose dense form is the dense gradient; the rest stay dense;
    torch's SparseAdam takes them."""
    sc = random_scene(170, n=100, cameras=2)
    w, wa = _weights((2, 48, 64, 3), 7), _weights((2, 48, 64, 1), 8)
    a = _grads(lambda d: splatkit.rasterization(**d), to(sc, device), DIFF, w, wa)
    leaves = {k: (v.detach().clone().requires_grad_(True) if k in DIFF else v) for k, v in to(sc, device).items()}
    img, alpha, meta = splatkit.rasterization(**leaves, packed=True, sparse_grad=True)
    ((img.double() * w.to(img.device)).sum() + (alpha.double() * wa.to(img.device)).sum()).backward()
    visible = torch.unique(meta["gaussian_ids"]).cpu()
    assert 0 < visible.numel() < 100  # the awkward scene has Gaussians no camera sees
    for k in DIFF:
        g = leaves[k].grad
        if k in ("means", "quats", "scales"):
            assert g.is_sparse and torch.equal(g.coalesce().indices()[0].cpu(), visible), k
            assert g._nnz() == visible.numel(), k  # one row per visible Gaussian
            g = g.to_dense()
        else:
            assert not g.is_sparse, k
        g = g.detach().cpu().double()
        if device == "cpu":
            assert torch.equal(g, a[k]), k
        else:  # CUDA float atomics sum in no fixed order: a rounding error that scales with the
            # summed terms, not with the element (one quat gradient of 2.7 differed by 5e-5 once);
            # elements far below the largest are checked loosely, which the CPU's bitwise check covers
            torch.testing.assert_close(g, a[k], atol=1e-5 * float(a[k].abs().max()), rtol=1e-5)
    opt = torch.optim.SparseAdam([leaves["means"]], lr=1e-2)
    before = leaves["means"].detach().clone()
    opt.step()
    moved = (leaves["means"].detach() != before).any(-1).cpu()
    assert moved[visible].all() and not moved[~torch.isin(torch.arange(100), visible)].any()
    with pytest.raises(ValueError, match="sparse_grad: needs packed=True"):
        splatkit.rasterization(**to(sc, device), packed=False, sparse_grad=True)
    batched = {k: (v[None] if k in ("means", "quats", "scales", "opacities", "colors", "viewmats", "Ks") else v)
               for k, v in to(sc, device).items()}
    with pytest.raises(ValueError, match="sparse_grad: not supported with batch"):
        splatkit.rasterization(**batched, sparse_grad=True)
    # the low-level projection alike
    cov, _ = splatkit.quat_scale_to_covar_preci(leaves["quats"].detach(), leaves["scales"].detach(), triu=True)
    m = leaves["means"].detach().clone().requires_grad_(True)
    out = splatkit.fully_fused_projection(m, None, leaves["quats"].detach(), leaves["scales"].detach(),
                                          leaves["viewmats"].detach(), leaves["Ks"], 64, 48, packed=True,
                                          sparse_grad=True)
    out[4].sum().backward()
    assert m.grad.is_sparse and torch.equal(m.grad.coalesce().indices()[0].cpu(), torch.unique(out[2]).cpu())
    with pytest.raises(ValueError, match="sparse_grad"):
        splatkit.fully_fused_projection(m, cov, None, None, leaves["viewmats"].detach(), leaves["Ks"], 64, 48,
                                        packed=False, sparse_grad=True)


@pytest.mark.parametrize("mode,channels,packed", [
    ("RGB+ED", 5, True), ("RGB+D", 5, True), ("RGB+ED", 3, True), ("RGB+D", 3, False), ("D", 3, True),
    ("RGB+ED", 3, "chunk1"), ("RGB", 5, "chunk2"), ("RGB+D", 4, True)])
def test_lanes_variant_matches_plain_loop(mode, channels, packed):
    """The lane-batched compositing loops (CUDA's: the forward by shuffles for chunks of > 4
    channels, else through a shared-memory slab two entries at a time; the backward through the
    slab, which holds the colours too for chunks of <= 3 channels; each warp walking only the
    entries that may touch its pixels) run on the CPU too, as one-lane warps: same results as the
    plain loop."""
    sc = random_scene(190, n=120, cameras=2, channels=channels)
    d = {"D": 1, "RGB": channels}.get(mode, channels + 1)
    w, wa = _weights((2, 48, 64, d), 3), _weights((2, 48, 64, 1), 4)
    diff = [k for k in DIFF if not (mode == "D" and k == "colors")]
    out = {}
    for lanes in (False, True):
        kw = dict(render_mode=mode, packed=packed is not False, _lanes=lanes)
        if isinstance(packed, str) and packed.startswith("chunk"):  # colours split into several narrow chunks
            kw["channel_chunk"] = int(packed[-1])
        img, alpha, _ = splatkit.rasterization(**sc, **kw)
        grads = _grads(lambda d: splatkit.rasterization(**d, **kw), sc, diff, w, wa)
        out[lanes] = (img, alpha, grads)
    torch.testing.assert_close(out[True][0], out[False][0], atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(out[True][1], out[False][1], atol=1e-6, rtol=1e-6)
    # The plain backward sums a chunk's channel products in four partial sums (chunks of >= 8
    # channels), the lanes one channel after channel: a float32 reassociation whose rounding
    # scales with the summed terms, not with the element. Both match float64 autograd through
    # the reference; between them, elements far below a tensor's largest are checked loosely.
    want = _grads(lambda d: ref.render(**d, render_mode=mode),
                  {k: (v.double() if isinstance(v, torch.Tensor) else v) for k, v in sc.items()}, diff, w, wa)
    for lanes in (False, True):
        _assert_grads_match(out[lanes][2], want)
    for k in diff:
        scale = float(out[False][2][k].abs().max())
        torch.testing.assert_close(out[True][2][k], out[False][2][k], atol=1e-5 * scale, rtol=1e-5)


@pytest.mark.parametrize("lanes", [False, True])
def test_tile_order_changes_only_the_launch_order(lanes):
    """``offsets_and_order`` gives isect_offset_encode's offsets and ranks the tiles by decreasing
    intersection count (ties by index, as a stable sort); ``deal`` spreads a ranking round a
    launch's pieces; compositing the tiles in that order, or any other, renders the same images
    and gradients as the image-major order."""
    import splatkit.compositing as comp
    from splatkit.tiles import offsets_and_order, tile_bits

    sc = random_scene(191, n=150, cameras=2, channels=4)
    _, _, meta = splatkit.rasterization(**sc, packed=False)
    ids = meta["isect_ids"]
    tbits = tile_bits(12)  # 4 x 3 tiles of 16 px
    flat_tile = (ids >> (32 + tbits)) * 12 + ((ids >> 32) & ((1 << tbits) - 1))  # from the keys alone
    counts = torch.bincount(flat_tile, minlength=24)
    assert counts.unique().numel() > 5  # the ranking is not trivial
    offsets, order = offsets_and_order(ids, 2, 4, 3)
    assert torch.equal(offsets.reshape(-1).long(), torch.cumsum(counts, 0) - counts) and order.dtype == torch.int32
    flat = offsets.reshape(-1)
    ranked = torch.sort(-counts, stable=True).indices
    assert torch.equal(order.long(), ranked)
    dealt = comp.deal(order, 3)  # 24 tiles: pieces of 8
    assert torch.equal(dealt.long(), torch.cat([ranked[0::3], ranked[1::3], ranked[2::3]]))
    assert comp.deal(order, 1) is order
    perm = torch.randperm(flat.numel(), generator=torch.Generator().manual_seed(5)).to(torch.int32)
    G = meta["means2d"].reshape(-1, 2).shape[0]
    w = _weights((2, 48, 64, 5), 9)
    results = []
    for o in (None, order, dealt, perm):
        leaves = [meta["means2d"].reshape(-1, 2).detach().clone().requires_grad_(),
                  meta["conics"].reshape(-1, 3).detach().clone().requires_grad_(),
                  meta["opacities"].reshape(-1).detach().clone().requires_grad_(),
                  sc["colors"].detach().clone().requires_grad_()]
        img, alpha = comp.composite(*leaves[:3], leaves[3], offsets, meta["flatten_ids"], 64, 48, 16,
                                    color_mod=150, depths=meta["depths"].reshape(-1), depth_mode="ED", tile_order=o,
                                    lanes=lanes)
        ((img.double() * w).sum() + alpha.double().sum()).backward()
        results.append((img, alpha, [t.grad for t in leaves]))
    assert G == 300
    for img, alpha, grads in results[1:]:
        assert torch.equal(img, results[0][0]) and torch.equal(alpha, results[0][1])  # pixels are independent
        for a, b in zip(grads, results[0][2]):  # (the gradient sums take the tiles in another order)
            torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_custom_ops_pass_opcheck():
    sc = random_scene(180, n=40, cameras=1, width=32, height=32)
    from splatkit.projection import _projection_op
    args = (sc["means"].requires_grad_(), None, sc["quats"].requires_grad_(), sc["scales"].requires_grad_(),
            sc["opacities"], sc["viewmats"], sc["Ks"], 32, 32, 0.3, 0.01, 1e10, 0.0, False)
    for tiles in ((), (16, 2, 2)):  # without and with the fused tile counts
        torch.library.opcheck(_projection_op.op, args + tiles,
                              test_utils=("test_schema", "test_autograd_registration", "test_faketensor"))


def test_compositing_and_binning_ops_pass_opcheck():
    """The compositing op, its backward op and the binning ops: schema, autograd registration
    and fake (meta) implementations that match the real outputs."""
    from splatkit.compositing import _composite_bwd_op, _composite_op
    from splatkit.tiles import _fill_sort_op, _offsets_op, offsets_and_order

    sc = random_scene(181, n=50, cameras=2, width=32, height=32, channels=5)
    _, _, meta = splatkit.rasterization(**sc, packed=False)
    utils = ("test_schema", "test_autograd_registration", "test_faketensor")
    flat = [meta["means2d"].reshape(-1, 2).requires_grad_(), meta["conics"].reshape(-1, 3),
            meta["opacities"].reshape(-1).contiguous(), sc["colors"].requires_grad_()]
    order = offsets_and_order(meta["isect_ids"], 2, 2, 2)[1]
    args = (*flat, None, 50, meta["depths"].reshape(-1), None, meta["isect_offsets"], order, meta["flatten_ids"],
            32, 32, 16, 2, 32, None, None)
    torch.library.opcheck(_composite_op.op, args, test_utils=utils)
    render, alphas, last_ids = _composite_op.op(*args)
    bwd_args = (*[t.detach() for t in flat], None, meta["depths"].reshape(-1), None, meta["isect_offsets"], order,
                meta["flatten_ids"], render, alphas, last_ids, torch.rand_like(render), torch.rand_like(alphas),
                50, 32, 32, 16, 2, 32, True, True)  # (the lane-batched loops, on the CPU)
    torch.library.opcheck(_composite_bwd_op.op, bwd_args, test_utils=utils)
    # without depth and absgrad: several empty outputs, which must not alias each other
    rgb_args = args[:6] + (None, None, args[8], None) + args[10:14] + (0, 32, None, None)  # image-major order too
    render, alphas, last_ids = _composite_op.op(*rgb_args)
    bwd_rgb = bwd_args[:5] + (None, None, bwd_args[7], None, bwd_args[9]) + (render, alphas, last_ids, torch.rand_like(render),
                                                      torch.rand_like(alphas), 50, 32, 32, 16, 0, 32, False, None)
    torch.library.opcheck(_composite_bwd_op.op, bwd_rgb, test_utils=utils)
    cum = torch.cumsum(meta["tiles_per_gauss"].reshape(-1), 0, dtype=torch.int32)
    n = int(cum[-1])
    fill_args = (meta["means2d"].reshape(-1, 2).detach(), meta["radii"].reshape(-1, 2), meta["depths"].reshape(-1),
                 cum, n, None, 50, 16, 2, 2, 3, 37)
    torch.library.opcheck(_fill_sort_op.op, fill_args, test_utils=utils)
    for with_order in (False, True):
        torch.library.opcheck(_offsets_op.op, (meta["isect_ids"], 2, 2, 2, with_order), test_utils=utils)
    from splatkit._host_read import _host_stats_op
    stats_args = (cum, None, cum, sc["means"], sc["quats"], sc["scales"], None, sc["opacities"], sc["colors"].detach(),
                  sc["viewmats"], sc["Ks"], None)
    torch.library.opcheck(_host_stats_op.op, stats_args, test_utils=utils)


@pytest.mark.parametrize("antialiased", [False, True])
def test_two_pass_packing_equals_the_dense_projection_gathered(antialiased):
    """The packed path's two passes against the dense projection indexed at its visible entries:
    index outputs, values (bitwise) and adjoints (the packed backward reads the pairs' gradients
    through the visibility scan); and the ops pass opcheck."""
    from splatkit.projection import _packed_op, _projection_op, _visibility_op, packed_pairs, visibility

    sc = random_scene(33, n=60, cameras=3)
    C, N = 3, 60
    names = ("means", "quats", "scales", "opacities", "viewmats")
    leaves = {k: sc[k].clone().requires_grad_(True) for k in names}
    args = (leaves["means"], None, leaves["quats"], leaves["scales"], leaves["opacities"], leaves["viewmats"],
            sc["Ks"], 64, 48, 0.3, 0.01, 1e10, 0.0, antialiased)
    radii, means2d, depths, conics, comps, tiles, vis = _projection_op(*args, 16, 4, 3, False)
    counts, slot = visibility(*args, False, 16, 4, 3)
    assert torch.equal(counts, tiles.reshape(-1)) and torch.equal(slot, torch.cumsum(vis.reshape(-1), 0, dtype=torch.int32))
    cum = torch.cumsum(counts, 0, dtype=torch.int32)
    nnz = int(slot[-1])
    out = packed_pairs(*args, False, slot, nnz, counts, cum)
    cam, gid = (radii > 0).all(-1).nonzero(as_tuple=True)
    src = cam * N + gid
    opac = leaves["opacities"][gid] * (comps.reshape(-1)[src] if antialiased else 1.0)
    want = (cam, gid, src.to(torch.int32), radii.reshape(-1, 2)[src], means2d.reshape(-1, 2)[src],
            depths.reshape(-1)[src], conics.reshape(-1, 3)[src], comps.reshape(-1)[src] if antialiased else None,
            opac, counts[src], cum[src])
    assert 0 < nnz < C * N
    for i, (a, b) in enumerate(zip(out, want)):
        if b is not None:
            assert a.dtype == b.dtype and torch.equal(a, b), i
    g = torch.Generator().manual_seed(32)
    float_outs = [4, 5, 6, 8] + ([7] if antialiased else [])
    ws = {i: torch.randn(want[i].shape, generator=g) for i in float_outs}
    ga = torch.autograd.grad(sum((out[i] * w).sum() for i, w in ws.items()), list(leaves.values()))
    gb = torch.autograd.grad(sum((want[i] * w).sum() for i, w in ws.items()), list(leaves.values()))
    for k, a, b in zip(names, ga, gb):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5, msg=k)
    utils = ("test_schema", "test_autograd_registration", "test_faketensor")
    plain = tuple(x.detach() if isinstance(x, torch.Tensor) else x for x in args)
    torch.library.opcheck(_visibility_op.op, plain + (16, 4, 3, False), test_utils=("test_schema", "test_faketensor"))
    torch.library.opcheck(_packed_op.op, args[:7] + (slot, counts, cum, nnz) + args[7:] + (False,), test_utils=utils)


@pytest.mark.parametrize("mode", ["RGB", "D", "RGB+ED"])
def test_rasterization_under_torch_compile(mode):
    """Every kernel is a registered custom op (backward passes too), so torch.compile traces the
    rasterizer with fake tensors: the only graph break is the one host read that sizes the
    intersection buffers (rasterization is traced on both sides of it: three graphs with the
    loss), and values and gradients equal eager mode's."""
    sc = random_scene(200, n=60, cameras=2, width=32, height=24)
    names = ("means", "quats", "scales", "opacities", "colors")
    w = _weights((2, 24, 32, {"RGB": 3, "D": 1, "RGB+ED": 4}[mode]), 5)

    def loss_of(*leaves):
        img, alpha, _ = splatkit.rasterization(**{**sc, **dict(zip(names, leaves))}, render_mode=mode)
        return (img.double() * w).sum() + alpha.double().sum()

    results, breaks, graphs = eager_and_compiled(loss_of, sc, names)
    assert len(breaks) == 1 and "_local_scalar_dense" in breaks[0] and "context manager" not in breaks[0], breaks
    assert graphs <= 3
    assert torch.equal(results[0][0], results[1][0])
    for name, a, b in zip(names, results[0][1], results[1][1]):
        if mode == "D" and name == "colors":  # depth only: colours get no gradient
            assert a is None and b is None
        else:
            assert torch.equal(a, b), name
