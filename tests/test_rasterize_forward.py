"""Forward rasterizer: every stage against the float64 reference in ``reference.py``."""

from __future__ import annotations

import math

import pytest
import torch

import splatkit
from conftest import CUDA, random_scene, to
import reference as ref


def _away_from_ties(pr, tol=1e-3):
    """Entries whose radius is not within ``tol`` of an integer (ceil may differ in float32)."""
    ok = torch.ones_like(pr["valid"])
    for k in ("extend_x", "extend_y"):
        e = pr[k].detach()
        frac = e - torch.floor(e)
        ok &= (frac > tol) & (frac < 1 - tol)
    return ok


def test_quat_scale_to_covar_preci(device):
    g = torch.Generator().manual_seed(0)
    q = torch.randn(50, 4, generator=g)
    s = torch.rand(50, 3, generator=g) + 0.1
    cov, pre = splatkit.quat_scale_to_covar_preci(q.to(device), s.to(device))
    rc, rp = ref.covar_preci(q.double(), s.double())
    torch.testing.assert_close(cov.cpu().double(), rc, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(pre.cpu().double(), rp, atol=1e-3, rtol=1e-5)
    ct, pt = splatkit.quat_scale_to_covar_preci(q.to(device), s.to(device), triu=True)
    assert ct.shape == (50, 6) and pt.shape == (50, 6)
    torch.testing.assert_close(ct.cpu().double(), rc[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]], atol=1e-5, rtol=1e-5)
    assert splatkit.quat_scale_to_covar_preci(q.to(device), s.to(device), compute_preci=False)[1] is None


@pytest.mark.parametrize("calc_comp", [False, True])
@pytest.mark.parametrize("cameras", [1, 3])
def test_projection_matches_reference(device, cameras, calc_comp):
    sc = random_scene(1 + cameras, n=200, cameras=cameras)
    d = to(sc, device)
    radii, m2, dep, con, comp = splatkit.fully_fused_projection(
        d["means"], None, d["quats"], d["scales"], d["viewmats"], d["Ks"], sc["width"], sc["height"],
        calc_compensations=calc_comp, opacities=d["opacities"])
    pr = ref.project(sc["means"].double(), sc["quats"].double(), sc["scales"].double(), sc["opacities"].double(),
                     sc["viewmats"].double(), sc["Ks"].double(), sc["width"], sc["height"], calc_compensations=calc_comp)
    ok = _away_from_ties(pr)
    assert ok.float().mean() > 0.95
    assert torch.equal(radii.cpu().long()[ok], pr["radii"][ok])
    v = pr["valid"] & ok
    # The scene's awkward Gaussians are culled in every camera they are made for.
    assert not pr["valid"][0, 0] and not pr["valid"][:, 1].any() and not pr["valid"][:, 5].any()
    assert v.sum() > 50
    torch.testing.assert_close(m2.cpu().double()[v], pr["means2d"][v], atol=2e-3, rtol=1e-5)
    torch.testing.assert_close(dep.cpu().double()[v], pr["depths"][v], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(con.cpu().double()[v], pr["conics"][v], atol=1e-5, rtol=1e-3)
    if calc_comp:
        torch.testing.assert_close(comp.cpu().double()[v], pr["comps"][v], atol=1e-5, rtol=1e-4)
    else:
        assert comp is None
    assert (m2.cpu()[~pr["valid"] & ok] == 0).all()  # culled entries are zeroed


def test_projection_packed_is_the_visible_subset(device):
    sc = to(random_scene(7, n=150, cameras=3), device)
    args = (sc["means"], None, sc["quats"], sc["scales"], sc["viewmats"], sc["Ks"], sc["width"], sc["height"])
    un = splatkit.fully_fused_projection(*args, opacities=sc["opacities"], calc_compensations=True)
    pk = splatkit.fully_fused_projection(*args, opacities=sc["opacities"], calc_compensations=True, packed=True)
    batch_ids, cam, gid = pk[:3]
    vis = (un[0] > 0).all(-1)
    c_ref, g_ref = torch.nonzero(vis, as_tuple=True)
    assert torch.equal(cam, c_ref) and torch.equal(gid, g_ref) and (batch_ids == 0).all()
    for u, p in zip(un, pk[3:]):
        assert torch.equal(u[c_ref, g_ref], p)


def test_projection_with_covars_equals_quats_scales(device):
    sc = to(random_scene(3, n=100, cameras=2), device)
    cov, _ = splatkit.quat_scale_to_covar_preci(sc["quats"], sc["scales"], triu=True)
    a = splatkit.fully_fused_projection(sc["means"], None, sc["quats"], sc["scales"], sc["viewmats"], sc["Ks"], 64, 48)
    b = splatkit.fully_fused_projection(sc["means"], cov, None, None, sc["viewmats"], sc["Ks"], 64, 48)
    assert torch.equal(a[0], b[0])
    torch.testing.assert_close(a[3], b[3], atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("tile_size", [8, 16])
def test_isect_tiles_and_offsets_match_brute_force(device, tile_size):
    sc = to(random_scene(11, n=180, cameras=3), device)
    W, H = sc["width"], sc["height"]
    radii, m2, dep, _, _ = splatkit.fully_fused_projection(
        sc["means"], None, sc["quats"], sc["scales"], sc["viewmats"], sc["Ks"], W, H, opacities=sc["opacities"])
    tw, th = math.ceil(W / tile_size), math.ceil(H / tile_size)
    tiles, ids, flat = splatkit.isect_tiles(m2, radii, dep, tile_size, tw, th)
    r_tiles, r_ids, r_flat = ref.intersections(m2.cpu(), radii.cpu(), dep.cpu(), tile_size, tw, th)
    assert torch.equal(tiles.cpu().long(), r_tiles)
    assert torch.equal(ids.cpu(), r_ids)
    assert torch.equal(flat.cpu().long(), r_flat)
    offsets = splatkit.isect_offset_encode(ids, 3, tw, th)
    assert offsets.shape == (3, th, tw) and offsets.dtype == torch.int32
    image_tile = (r_ids >> 32)
    tbits = int(math.floor(math.log2(tw * th))) + 1
    linear = (image_tile >> tbits) * (tw * th) + (image_tile & ((1 << tbits) - 1))
    want = torch.searchsorted(linear, torch.arange(3 * tw * th))
    assert torch.equal(offsets.cpu().reshape(-1).long(), want)


def test_offsets_and_order_on_skewed_keys(device):
    """Offsets (a binary search per tile) and the busiest-first ranking on synthetic sorted keys:
    one tile holds most intersections, some tiles none (first and last included), and some
    depths are 0, i.e. keys equal to their tile's smallest key."""
    from splatkit.tiles import offsets_and_order, tile_bits

    g = torch.Generator().manual_seed(8)
    I, tw, th = 3, 5, 4
    T, tb = I * tw * th, tile_bits(tw * th)
    counts = torch.randint(0, 4, (T,), generator=g)
    counts[0], counts[7], counts[11], counts[T - 1] = 0, 600, 150, 0  # sort keys on both sides of 512
    flat = torch.repeat_interleave(torch.arange(T), counts)
    depth = torch.randint(0, 2**31, (flat.numel(),), generator=g)
    depth[::5] = 0
    prefix = ((torch.arange(T) // (tw * th)) << (32 + tb)) | ((torch.arange(T) % (tw * th)) << 32)
    keys = torch.sort(prefix[flat] | depth).values
    offsets, order = offsets_and_order(keys.to(device), I, tw, th)
    assert offsets.shape == (I, th, tw)
    assert torch.equal(offsets.cpu().reshape(-1).long(), torch.searchsorted(keys, prefix))
    assert torch.equal(splatkit.isect_offset_encode(keys.to(device), I, tw, th).cpu(), offsets.cpu())
    assert torch.equal(order.cpu().long(), torch.sort(-counts, stable=True).indices)
    empty, identity = offsets_and_order(keys[:0].to(device), I, tw, th)
    assert not empty.any() and torch.equal(identity.cpu().long(), torch.arange(T))


def test_isect_tiles_packed_equals_unpacked(device):
    sc = to(random_scene(12, n=120, cameras=2), device)
    W, H = sc["width"], sc["height"]
    args = (sc["means"], None, sc["quats"], sc["scales"], sc["viewmats"], sc["Ks"], W, H)
    radii, m2, dep, _, _ = splatkit.fully_fused_projection(*args, opacities=sc["opacities"])
    _, cam, gid, pr, pm, pd, _, _ = splatkit.fully_fused_projection(*args, opacities=sc["opacities"], packed=True)
    t_u, ids_u, flat_u = splatkit.isect_tiles(m2, radii, dep, 16, 4, 3)
    t_p, ids_p, flat_p = splatkit.isect_tiles(pm, pr, pd, 16, 4, 3, packed=True, n_images=2, image_ids=cam, gaussian_ids=gid)
    assert torch.equal(ids_u, ids_p)
    # Packed flat ids index the packed list; map them back to (camera * N + gaussian).
    assert torch.equal(flat_u.long(), (cam * 120 + gid)[flat_p.long()])


@pytest.mark.parametrize("channels", [1, 3, 32, 64, 129])
def test_rasterize_to_pixels_matches_reference(device, channels):
    sc = random_scene(20 + channels, n=150, cameras=2, channels=channels, per_camera_colors=True)
    d = to(sc, device)
    W, H = sc["width"], sc["height"]
    radii, m2, dep, con, _ = splatkit.fully_fused_projection(
        d["means"], None, d["quats"], d["scales"], d["viewmats"], d["Ks"], W, H, opacities=d["opacities"])
    tiles, ids, flat = splatkit.isect_tiles(m2, radii, dep, 16, 4, 3)
    offsets = splatkit.isect_offset_encode(ids, 2, 4, 3)
    opac = d["opacities"].expand(2, -1).contiguous()
    bg = torch.rand(2, channels, generator=torch.Generator().manual_seed(5)).to(device)
    img, alpha = splatkit.rasterize_to_pixels(m2, con, d["colors"], opac, W, H, 16, offsets, flat, backgrounds=bg)
    assert img.shape == (2, H, W, channels) and alpha.shape == (2, H, W, 1)
    rect = ref.tile_rects(m2.cpu(), radii.cpu(), 16, 4, 3)
    for c in range(2):
        v = (radii[c] > 0).all(-1).cpu()
        f, _, a = ref.composite_image(m2[c].cpu()[v], con[c].cpu()[v], opac[c].cpu()[v], sc["colors"][c][v],
                                      dep[c].cpu()[v], rect[c][v], W, H, 16, bg[c].cpu())
        assert (img[c].cpu().double() - f).abs().max() < 1e-4
        assert (alpha[c, ..., 0].cpu().double() - a).abs().max() < 1e-4


MODES = ["RGB", "D", "ED", "RGB+D", "RGB+ED"]


@pytest.mark.parametrize("render_mode", MODES)
@pytest.mark.parametrize("packed", [True, False])
def test_rasterization_matches_reference(device, render_mode, packed):
    sc = random_scene(30 + MODES.index(render_mode), n=160, cameras=3, channels=3)
    d = to(sc, device)
    bg = torch.rand(3, 3, generator=torch.Generator().manual_seed(1))
    img, alpha, meta = splatkit.rasterization(**d, render_mode=render_mode, packed=packed, backgrounds=bg.to(device))
    r_img, r_alpha, _ = ref.render(**sc, render_mode=render_mode, backgrounds=bg)
    assert img.shape == r_img.shape and alpha.shape == r_alpha.shape
    assert (img.cpu().double() - r_img).abs().max() < 1e-4
    assert (alpha.cpu().double() - r_alpha).abs().max() < 1e-4
    for key in ("radii", "means2d", "depths", "conics", "opacities", "tiles_per_gauss", "isect_ids", "flatten_ids",
                "isect_offsets", "width", "height", "tile_size", "n_cameras", "camera_ids", "gaussian_ids"):
        assert key in meta
    assert meta["n_cameras"] == 3 and meta["isect_offsets"].shape == (3, 3, 4)


@pytest.mark.skipif(not CUDA, reason="needs CUDA")
@pytest.mark.parametrize("channels,mode", [(3, "RGB+ED"), (4, "RGB+ED"), (3, "D")])
def test_cuda_tile_order_matches_reference(channels, mode):
    """On CUDA, tiles in image-major order and busiest first (the default for these widths) both
    render as the reference, the same pixels bit for bit (colours staged, read by index, or none;
    the staged forward takes its entries two at a time), with the same gradients up to the order
    of the atomics."""
    from splatkit.compositing import composite
    from splatkit.tiles import isect_offset_encode, offsets_and_order

    sc = random_scene(80 + channels, n=400, cameras=2, channels=channels)
    d = to(sc, "cuda")
    r_img, r_alpha, _ = ref.render(**sc, render_mode=mode)
    out, grads = [], []
    names = ("means2d", "conics", "opacities") + (("colors",) if mode != "D" else ())
    _, _, meta = splatkit.rasterization(**d, packed=False)
    C, N = 2, sc["means"].shape[0]
    depth_mode = {"D": "D", "RGB+ED": "ED"}[mode]
    for ordered in (False, True):
        offsets, order = offsets_and_order(meta["isect_ids"], C, meta["tile_width"], meta["tile_height"])
        if not ordered:
            offsets, order = isect_offset_encode(meta["isect_ids"], C, meta["tile_width"], meta["tile_height"]), None
        leaves = {"means2d": meta["means2d"].reshape(-1, 2), "conics": meta["conics"].reshape(-1, 3),
                  "opacities": meta["opacities"].reshape(-1), "colors": d["colors"]}
        leaves = {k: v.detach().clone().requires_grad_(k in names) for k, v in leaves.items()}
        img, alpha = composite(leaves["means2d"], leaves["conics"], leaves["opacities"],
                               leaves["colors"] if mode != "D" else None, offsets, meta["flatten_ids"],
                               sc["width"], sc["height"], 16, color_mod=N, depths=meta["depths"].reshape(-1),
                               depth_mode=depth_mode, tile_order=order)
        assert (img.cpu().double() - r_img).abs().max() < 1e-4
        assert (alpha.cpu().double() - r_alpha).abs().max() < 1e-4
        (img.square().sum() + alpha.sum()).backward()
        out.append((img.detach(), alpha.detach()))
        grads.append([leaves[k].grad for k in names])
    # the launch order changes no pixel's computation
    assert torch.equal(out[1][0], out[0][0]) and torch.equal(out[1][1], out[0][1])
    for a, b in zip(*grads):  # (CUDA float atomics sum in no fixed order)
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("channels", [1, 32, 64, 129])
def test_rasterization_feature_widths(device, channels):
    sc = random_scene(40 + channels, n=140, cameras=2, channels=channels, per_camera_colors=channels == 64)
    d = to(sc, device)
    img, alpha, _ = splatkit.rasterization(**d, render_mode="RGB+ED", packed=channels % 2 == 1)
    r_img, r_alpha, _ = ref.render(**sc, render_mode="RGB+ED")
    assert img.shape == (2, 48, 64, channels + 1)
    assert (img.cpu().double() - r_img).abs().max() < 1e-4
    assert (alpha.cpu().double() - r_alpha).abs().max() < 1e-4


@pytest.mark.parametrize("sh_degree", [0, 1, 2, 3, 4])
def test_rasterization_sh_colors(device, sh_degree):
    sc = random_scene(50 + sh_degree, n=120, cameras=2)
    sc["colors"] = torch.randn(120, 25, 3, generator=torch.Generator().manual_seed(sh_degree)) * 0.3
    d = to(sc, device)
    for packed in (True, False):
        img, _, _ = splatkit.rasterization(**d, sh_degree=sh_degree, packed=packed)
        r_img, _, _ = ref.render(**sc, sh_degree=sh_degree)
        assert (img.cpu().double() - r_img).abs().max() < 1e-4


def test_rasterization_antialiased_and_covars(device):
    sc = random_scene(60, n=150, cameras=2)
    d = to(sc, device)
    img, alpha, _ = splatkit.rasterization(**d, rasterize_mode="antialiased", render_mode="RGB+D")
    r_img, r_alpha, _ = ref.render(**sc, rasterize_mode="antialiased", render_mode="RGB+D")
    assert (img.cpu().double() - r_img).abs().max() < 1e-4
    cov, _ = ref.covar_preci(sc["quats"].double(), sc["scales"].double())
    img2, _, _ = splatkit.rasterization(**{**d, "quats": None, "scales": None}, covars=cov.float().to(device))
    r2, _, _ = ref.render(**{**sc, "quats": None, "scales": None}, covars=cov)
    assert (img2.cpu().double() - r2).abs().max() < 1e-4


def test_packed_and_unpacked_render_identically(device):
    sc = to(random_scene(70, n=200, cameras=3, channels=32), device)
    a = splatkit.rasterization(**sc, packed=True, render_mode="RGB+ED")
    b = splatkit.rasterization(**sc, packed=False, render_mode="RGB+ED")
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


@pytest.mark.parametrize("packed", [True, False])
@pytest.mark.parametrize("tile_size", [8, 16])
def test_rasterization_binning_equals_isect_tiles(device, packed, tile_size):
    """rasterization's fused tile counts and its intersections equal isect_tiles (checked against
    brute force above) on its own projected entries."""
    sc = to(random_scene(72, n=150, cameras=2, channels=3), device)
    _, _, meta = splatkit.rasterization(**sc, packed=packed, tile_size=tile_size, render_mode="RGB+ED")
    tpg, isect_ids, flatten_ids = splatkit.isect_tiles(
        meta["means2d"], meta["radii"], meta["depths"], tile_size, meta["tile_width"], meta["tile_height"],
        packed=packed, n_images=2, **({"image_ids": meta["camera_ids"]} if packed else {}))
    assert torch.equal(meta["tiles_per_gauss"], tpg)
    assert torch.equal(meta["isect_ids"], isect_ids) and torch.equal(meta["flatten_ids"], flatten_ids)


@pytest.mark.parametrize("packed", [True, False])
def test_intersection_total_guard(device, packed, monkeypatch):
    """Where the int32 tile scan could overflow, the exact total is read with the other counts
    (same renders and meta, the packed size still found) and a total past the limit is an error."""
    from splatkit import tiles

    sc = to(random_scene(71, n=120, cameras=2, channels=3), device)
    img, alpha, meta = splatkit.rasterization(**sc, packed=packed, render_mode="RGB+ED")
    n_isects = meta["isect_ids"].numel()
    assert n_isects > 10
    monkeypatch.setattr(tiles, "INT32_LIMIT", n_isects + 1)  # guard on (C * N * tiles >> limit), total fits
    img2, alpha2, meta2 = splatkit.rasterization(**sc, packed=packed, render_mode="RGB+ED")
    assert torch.equal(img, img2) and torch.equal(alpha, alpha2)
    assert torch.equal(meta["flatten_ids"], meta2["flatten_ids"])
    if packed:
        assert torch.equal(meta["gaussian_ids"], meta2["gaussian_ids"])
    monkeypatch.setattr(tiles, "INT32_LIMIT", n_isects)
    with pytest.raises(ValueError, match="tile intersections"):
        splatkit.rasterization(**sc, packed=packed, render_mode="RGB+ED")
    with pytest.raises(ValueError, match="tile intersections"):
        splatkit.isect_tiles(meta["means2d"], meta["radii"], meta["depths"], 16, meta["tile_width"],
                             meta["tile_height"], packed=packed, n_images=2,
                             **({"image_ids": meta["camera_ids"]} if packed else {}))


def test_single_isotropic_gaussian_analytic(device):
    """One isotropic Gaussian on the optical axis: peak, profile and footprint in closed form."""
    W = H = 64
    f, z, s, o = 80.0, 2.0, 0.05, 0.8
    var = (f * s / z) ** 2 + 0.3  # screen variance after the eps2d dilation, pixels^2
    means = torch.tensor([[0.0, 0.0, z]])
    img, alpha, meta = splatkit.rasterization(
        means.to(device), torch.tensor([[1.0, 0, 0, 0]]).to(device), torch.full((1, 3), s).to(device),
        torch.tensor([o]).to(device), torch.ones(1, 1).to(device), torch.eye(4)[None].to(device),
        torch.tensor([[[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]]]).to(device), W, H)
    a = alpha[0, ..., 0].cpu().double()
    # Pixel centres are at +0.5: the four central pixels sit at distance^2 = 0.5 from the mean.
    peak = o * math.exp(-0.5 * 0.5 / var)
    assert abs(a.max().item() - peak) < 1e-5
    assert torch.allclose(a[31:33, 31:33], torch.full((2, 2), peak, dtype=torch.float64), atol=1e-5)
    yy, xx = torch.meshgrid(torch.arange(H) + 0.5 - H / 2, torch.arange(W) + 0.5 - W / 2, indexing="ij")
    r2 = (xx**2 + yy**2).double()
    model = o * torch.exp(-0.5 * r2 / var)
    radius = math.ceil(min(3.33, math.sqrt(2 * math.log(255 * o))) * math.sqrt(var))
    assert meta["radii"].cpu().tolist() == [[radius, radius]]
    inside = model >= 1 / 255
    assert torch.allclose(a[inside], model[inside], atol=1e-5)
    assert (a[~inside] == 0).all()
    # Footprint: the disc where alpha >= 1/255, of area about 2 pi var ln(255 o).
    area = 2 * math.pi * var * math.log(255 * o)
    assert abs(inside.sum().item() - area) < 0.08 * area
    assert torch.allclose(img[0, ..., 0].cpu().double(), a, atol=1e-6)  # colour 1 gives alpha


def test_empty_and_fully_culled_scenes_render_background(device):
    bg = torch.tensor([[0.2, 0.4, 0.6]], device=device)
    K = torch.tensor([[[50.0, 0, 16], [0, 50.0, 16], [0, 0, 1]]], device=device)
    vm = torch.eye(4, device=device)[None]
    e = lambda *s: torch.zeros(*s, device=device)
    img, alpha, meta = splatkit.rasterization(e(0, 3), e(0, 4), e(0, 3), e(0), e(0, 3), vm, K, 32, 32, backgrounds=bg)
    assert torch.equal(img, bg.view(1, 1, 1, 3).expand(1, 32, 32, 3)) and (alpha == 0).all()
    assert meta["isect_ids"].numel() == 0
    behind = torch.tensor([[0.0, 0.0, -1.0]], device=device)
    q = torch.tensor([[1.0, 0, 0, 0]], device=device)
    img, alpha, _ = splatkit.rasterization(behind, q, e(1, 3) + 0.1, e(1) + 0.9, e(1, 3), vm, K, 32, 32, backgrounds=bg,
                                           render_mode="RGB+ED")
    assert torch.allclose(img[..., :3], bg.view(1, 1, 1, 3).expand(1, 32, 32, 3)) and (img[..., 3] == 0).all()
    assert (alpha == 0).all()


def test_warp_culling_never_drops_a_contributor():
    """``may_touch`` (a warp's test whether a Gaussian can reach the alpha threshold anywhere in
    the box of its pixel centres) against brute force in float64 over the pixel centres: it
    keeps every Gaussian that contributes to some pixel (else renders would change), and drops
    most of those that contribute to none (else it would save nothing)."""
    import warp as wp

    from splatkit.kernels import composite as K

    @wp.kernel
    def touch(xy: wp.array(dtype=wp.vec2), co: wp.array(dtype=wp.vec3), op: wp.array(dtype=float),
              box: wp.array(dtype=wp.vec4), out: wp.array(dtype=wp.int32)):
        t = wp.tid()
        b = box[t]
        out[t] = wp.int32(K.may_touch(xy[t], co[t], op[t], b[0], b[1], b[2], b[3]))

    g = torch.Generator().manual_seed(5)
    n = 6000
    sizes = torch.tensor([[8, 4], [1, 1], [16, 16], [16, 2]]).repeat(n // 4, 1)  # a warp's pixels, one, a tile
    x0 = torch.randint(0, 40, (n,), generator=g).double() + 0.5
    y0 = torch.randint(0, 40, (n,), generator=g).double() + 0.5
    box = torch.stack([x0, x0 + sizes[:, 0] - 1, y0, y0 + sizes[:, 1] - 1], 1)
    # anisotropic conics of all orientations, from sub-pixel to tens of pixels; opacities
    # around the threshold too
    ang = torch.rand(n, generator=g, dtype=torch.float64) * math.pi
    s1 = torch.exp(torch.rand(n, generator=g, dtype=torch.float64) * 5 - 1.5)
    s2 = s1 * torch.exp(-torch.rand(n, generator=g, dtype=torch.float64) * 3)
    c, s_ = torch.cos(ang), torch.sin(ang)
    cov = torch.stack([c * c * s1**2 + s_ * s_ * s2**2, c * s_ * (s1**2 - s2**2), s_ * s_ * s1**2 + c * c * s2**2], 1)
    det = cov[:, 0] * cov[:, 2] - cov[:, 1] ** 2
    conic = torch.stack([cov[:, 2] / det, -cov[:, 1] / det, cov[:, 0] / det], 1)
    op = torch.rand(n, generator=g, dtype=torch.float64)
    op[::7] = 1.0 / 255.0 * (1 + 0.01 * torch.randn(len(op[::7]), generator=g, dtype=torch.float64))
    op[::11] = 2.0  # above 1: the SIGMA_CUTOFF bound applies
    centre = box[:, [0, 2]] + torch.rand(n, 2, generator=g, dtype=torch.float64) * 40 - 12
    xy32, co32, op32 = centre.float(), conic.float(), op.float()

    out = wp.zeros(n, dtype=wp.int32, device="cpu")
    wp.launch(touch, dim=n, inputs=[wp.from_torch(xy32, dtype=wp.vec2), wp.from_torch(co32, dtype=wp.vec3),
                                    wp.from_torch(op32), wp.from_torch(box.float().contiguous(), dtype=wp.vec4), out],
              device="cpu")
    kept = wp.to_torch(out).bool()

    # brute force: every pixel centre of the box, as the compositing loop tests it (float32 inputs)
    gx = torch.arange(16, dtype=torch.float64)
    px = box[:, 0, None, None] + gx[None, None, :]  # [n, 1, 16] columns
    py = box[:, 2, None, None] + gx[None, :, None]  # [n, 16, 1] rows
    inside = (px <= box[:, 1, None, None]) & (py <= box[:, 3, None, None])
    dx = xy32[:, 0, None, None].double() - px
    dy = xy32[:, 1, None, None].double() - py
    a, b, cc = (co32[:, i, None, None].double() for i in range(3))
    sigma = 0.5 * (a * dx * dx + cc * dy * dy) + b * dx * dy
    alpha = torch.clamp(op32[:, None, None].double() * torch.exp(-sigma), max=0.999)
    contributes = (inside & (sigma >= 0) & (sigma <= 5.55) & (alpha >= 1.0 / 255.0)).flatten(1).any(1)
    assert contributes.sum() > n // 5 and (~contributes).sum() > n // 5  # both kinds well represented
    assert not (contributes & ~kept).any(), "a Gaussian that reaches a pixel of the box was dropped"
    assert (~kept & ~contributes).sum() >= 0.9 * (~contributes).sum()
    # not positive definite: always kept; zero opacity: never; a NaN opacity or mean: kept, as
    # the loops' min(0.999, NaN) = 0.999 lets it through (the public API refuses NaN inputs)
    nan = float("nan")
    edge = wp.zeros(4, dtype=wp.int32, device="cpu")
    wp.launch(touch, dim=4, inputs=[wp.array([[100.0, 100.0]] * 2 + [[3.0, 2.0], [nan, 2.0]], dtype=wp.vec2),
                                    wp.array([[1.0, 2.0, 1.0]] + [[1.0, 0.0, 1.0]] * 3, dtype=wp.vec3),
                                    wp.array([1.0, 0.0, nan, 0.5], dtype=float),
                                    wp.array([[0.5, 7.5, 0.5, 3.5]] * 4, dtype=wp.vec4), edge], device="cpu")
    assert edge.numpy().tolist() == [1, 0, 1, 1]


def test_odd_image_sizes_and_tile_sizes(device):
    sc = random_scene(80, n=120, cameras=1, width=37, height=21)
    d = to(sc, device)
    for ts in ((4, 16) if device == "cpu" else (8, 16)):  # CUDA needs whole warps per tile
        img, alpha, _ = splatkit.rasterization(**d, tile_size=ts, render_mode="RGB+D")
        r_img, r_alpha, _ = ref.render(**sc, tile_size=ts, render_mode="RGB+D")
        assert img.shape == (1, 21, 37, 4)
        assert (img.cpu().double() - r_img).abs().max() < 1e-4


def _bad(sc, **change):
    d = dict(sc)
    d.update(change)
    return d


def _with(t, index, value):
    t = t.clone()
    t[index] = value
    return t


@pytest.mark.parametrize("case, match", [
    (lambda sc: _bad(sc, means=sc["means"][:, :2]), r"means: expected shape \[\.\.\., \*, 3\]"),
    (lambda sc: _bad(sc, quats=sc["quats"][:-1]), r"quats: expected shape \[20, 4\]"),
    (lambda sc: _bad(sc, scales=sc["scales"].double()), r"scales: expected dtype torch.float32"),
    (lambda sc: _bad(sc, opacities=sc["opacities"][:, None]), r"opacities: expected shape \[20\]"),
    (lambda sc: _bad(sc, colors=sc["colors"][0]), r"colors: expected \[\.\.\., N, D\] or \[\.\.\., C, N, D\]"),
    (lambda sc: _bad(sc, colors=sc["colors"][:, :0]), r"colors: expected at least one channel"),
    (lambda sc: _bad(sc, viewmats=sc["viewmats"][:0]), r"viewmats: expected at least one camera"),
    (lambda sc: _bad(sc, Ks=sc["Ks"][:, :2]), r"Ks: expected shape \[1, 3, 3\]"),
    (lambda sc: _bad(sc, width=0), r"width: expected an integer >= 1, got 0"),
    (lambda sc: _bad(sc, height=2.5), r"height: expected an integer >= 1, got 2.5"),
    (lambda sc: _bad(sc, render_mode="RGBD"), r"render_mode: expected one of"),
    (lambda sc: _bad(sc, rasterize_mode="fancy"), r"rasterize_mode: expected 'classic' or 'antialiased'"),
    (lambda sc: _bad(sc, tile_size=0), r"tile_size: expected an integer in 1..32"),
    (lambda sc: _bad(sc, sh_degree=5), r"sh_degree: expected None or an integer in 0..4"),
    (lambda sc: _bad(sc, backgrounds=torch.zeros(1, 2)), r"backgrounds: expected shape \[1, 3\]"),
    (lambda sc: _bad(sc, camera_model="ftheta"), r"camera_model: expected one of"),
    (lambda sc: _bad(sc, with_ut=True), r"with_ut: not supported with packed=True"),
    (lambda sc: _bad(sc, masks=None), r"masks: not supported"),
    (lambda sc: _bad(sc, means=sc["means"].to("meta")), r"expected all inputs on one device"),
    (lambda sc: _bad(sc, means=_with(sc["means"], (3, 1), float("nan"))), r"means: contains NaN or infinite"),
    (lambda sc: _bad(sc, colors=_with(sc["colors"], (7, 2), float("inf"))), r"colors: contains NaN or infinite"),
    (lambda sc: _bad(sc, viewmats=_with(sc["viewmats"], (0, 0, 3), float("-inf"))), r"viewmats: contains NaN"),
    (lambda sc: _bad(sc, quats=_with(sc["quats"], (19, 3), float("nan"))), r"quats: contains NaN"),
    (lambda sc: _bad(sc, scales=_with(sc["scales"], (0, 0), float("inf"))), r"scales: contains NaN"),
    (lambda sc: _bad(sc, opacities=_with(sc["opacities"], 19, float("nan"))), r"opacities: contains NaN"),
    (lambda sc: _bad(sc, Ks=_with(sc["Ks"], (0, 2, 2), float("nan"))), r"Ks: contains NaN"),
    (lambda sc: _bad(sc, backgrounds=torch.tensor([[0.0, float("inf"), 0.0]])), r"backgrounds: contains NaN"),
    # two bad inputs: the first in the documented order is named
    (lambda sc: _bad(sc, means=_with(sc["means"], (0, 0), float("nan")), colors=_with(sc["colors"], (0, 0), float("nan"))),
     r"^means: contains NaN"),
    (lambda sc: _bad(sc, Ks=_with(sc["Ks"], (0, 0, 0), float("inf")), backgrounds=torch.tensor([[float("nan")] * 3])),
     r"^Ks: contains NaN"),
    (lambda sc: _bad(sc, quats=None, scales=None, covars=torch.eye(3).expand(20, 3, 3).clone().index_put_(
        (torch.tensor(5), torch.tensor(1), torch.tensor(0)), torch.tensor(float("nan")))), r"covars: contains NaN"),
])
def test_rasterization_bad_input_raises_value_error(case, match):
    """Bad input: a ValueError naming the argument and what was expected (before any kernel
    runs for shapes, dtypes and devices; from the one host read for non-finite values)."""
    sc = random_scene(300, n=20, cameras=1, width=16, height=16)
    with pytest.raises(ValueError, match=match):
        splatkit.rasterization(**case(sc))


@pytest.mark.parametrize("grid", [False, True])
@pytest.mark.parametrize("name", ["means", "quats", "scales", "covars", "opacities", "colors", "viewmats", "Ks",
                                  "backgrounds"])
def test_host_read_flags_exactly_the_non_finite_inputs(device, name, grid, monkeypatch):
    """The one host read (one launch over the longest input, split over CPU threads): a NaN or an
    infinity anywhere in one input (first, last, or deep in a later thread's piece) flags that
    input and no other; the scan totals are their last values, or the exact int64 sum. Small
    GRID and CPU_RUN make threads walk several elements in both layouts (``grid``: CUDA's
    strided walk, on the CPU too; else contiguous runs, split over 3 CPU threads), and the
    longest input (210,700 elements) does not divide into them."""
    from splatkit._host_read import host_stats, non_finite

    def host_read(scan0, exact0, scan1, inputs):
        total, nnz, *flags = host_stats(scan0, exact0, scan1, inputs, grid=grid, grid_threads=1000,
                                        cpu_run=1000).tolist()
        return total, nnz, non_finite(inputs, flags)

    monkeypatch.setenv("SPLATKIT_CPU_THREADS", "3")
    sizes = {"means": (700, 3), "quats": (700, 4), "scales": (700, 3), "covars": (700, 3, 3), "opacities": (700,),
             "colors": (700, 301), "viewmats": (2, 4, 4), "Ks": (2, 3, 3), "backgrounds": (2, 301)}
    g = torch.Generator().manual_seed(list(sizes).index(name))
    clean = {k: torch.randn(v, generator=g).to(device) for k, v in sizes.items()}
    counts = torch.randint(0, 9, (5000,), generator=g, dtype=torch.int32)
    scan0 = torch.cumsum(counts, 0, dtype=torch.int32).to(device)
    scan1 = torch.cumsum(counts % 2, 0, dtype=torch.int32).to(device)
    assert host_read(scan0, None, scan1, clean) == (int(counts.sum()), int((counts % 2).sum()), [])
    big = torch.tensor([5_000_000_123], dtype=torch.int64, device=device)  # past int32
    assert host_read(scan0[:0], big, None, {**clean, "covars": None}) == (5_000_000_123, 0, [])
    assert host_read(scan0[:0], None, scan1[:0], {}) == (0, 0, [])
    n = clean[name].numel()
    for index, value in ((0, float("nan")), (n - 1, float("inf")), ((2 * n) // 3, float("-inf"))):
        bad = clean[name].clone()
        bad.view(-1)[index] = value
        assert host_read(scan0, None, None, {**clean, name: bad}) == (int(counts.sum()), 0, [name]), (index, value)


def test_host_read_refuses_inputs_past_int32_sizes():
    from splatkit._host_read import host_stats

    huge = torch.zeros(1).expand(2**31)  # (no memory behind it)
    with pytest.raises(ValueError, match=r"colors: 2147483648 elements; at most 2147483647"):
        host_stats(torch.zeros(1, dtype=torch.int32), None, None, {"colors": huge})


def test_tile_scan_gives_the_exact_total_past_int32():
    """Where the int32 scan could overflow, tile_scan adds the exact int64 sum (the scan's last
    value has wrapped) and check_total refuses it; below that, no extra sum."""
    from splatkit.tiles import check_total, tile_scan

    counts = torch.full((3,), 2**30, dtype=torch.int32)
    cum, exact = tile_scan(counts, 2**29)
    assert exact is not None and int(exact) == 3 * 2**30 and int(cum[-1]) != 3 * 2**30
    with pytest.raises(ValueError, match="tile intersections"):
        check_total(int(exact))
    cum, exact = tile_scan(torch.tensor([3, 0, 5], dtype=torch.int32), 16)
    assert exact is None and cum.tolist() == [3, 3, 8]


def test_covars_make_quats_and_scales_ignored(device):
    """With covars, quats and scales are not read (as in gsplat): not checked for values or dtype."""
    sc = to(random_scene(302, n=30, cameras=1, width=32, height=32), device)
    covars = ref.covar_preci(sc["quats"].double(), sc["scales"].double())[0].float()
    base = {k: v for k, v in sc.items() if k not in ("quats", "scales")}
    img, alpha, _ = splatkit.rasterization(**base, quats=None, scales=None, covars=covars)
    junk = torch.full((30, 4), float("nan"), dtype=torch.float64, device=device)
    img2, alpha2, _ = splatkit.rasterization(**base, quats=junk, scales=junk[:, :3], covars=covars)
    assert torch.equal(img, img2) and torch.equal(alpha, alpha2)


def test_low_level_functions_bad_input_raise_value_error():
    sc = random_scene(301, n=20, cameras=1, width=16, height=16)
    args = (sc["means"], None, sc["quats"], sc["scales"], sc["viewmats"], sc["Ks"], 16, 16)
    with pytest.raises(ValueError, match=r"quats: expected shape \[20, 4\]"):
        splatkit.fully_fused_projection(sc["means"], None, sc["quats"][:3], *args[3:])
    with pytest.raises(ValueError, match="quats, scales: both are required"):
        splatkit.fully_fused_projection(sc["means"], None, None, None, *args[4:])
    radii, means2d, depths, conics, _ = splatkit.fully_fused_projection(*args)
    with pytest.raises(ValueError, match="n_images, image_ids: required when packed=True"):
        splatkit.isect_tiles(means2d[0], radii[0], depths[0], 16, 1, 1, packed=True)
    with pytest.raises(ValueError, match="radii: expected dtype torch.int32"):
        splatkit.isect_tiles(means2d, radii.float(), depths, 16, 1, 1)
    with pytest.raises(ValueError, match="isect_ids: expected dtype torch.int64"):
        splatkit.isect_offset_encode(torch.zeros(4, dtype=torch.int32), 1, 1, 1)
    _, isect_ids, flatten_ids = splatkit.isect_tiles(means2d, radii, depths, 16, 1, 1)
    offsets = splatkit.isect_offset_encode(isect_ids, 1, 1, 1)
    colors = sc["colors"][None].expand(1, 20, 3)
    with pytest.raises(ValueError, match=r"masks: expected shape \[1, 1, 1\]"):
        splatkit.rasterize_to_pixels(means2d, conics, colors, sc["opacities"][None], 16, 16, 16, offsets, flatten_ids,
                                     masks=torch.ones(1, 2, 1, dtype=torch.bool))
    with pytest.raises(ValueError, match="masks: expected dtype torch.bool"):
        splatkit.rasterize_to_pixels(means2d, conics, colors, sc["opacities"][None], 16, 16, 16, offsets, flatten_ids,
                                     masks=torch.ones(1, 1, 1))
    with pytest.raises(ValueError, match="does not cover 32x16"):
        splatkit.rasterize_to_pixels(means2d, conics, colors, sc["opacities"][None], 32, 16, 16, offsets, flatten_ids)
