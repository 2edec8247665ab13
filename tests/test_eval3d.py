"""The 3D-evaluated compositing (``rasterize_to_pixels_eval3d``, ``with_eval3d=True``) and its
camera rays, against a float64 reference written from the formulas, an analytic case and
OpenCV's own undistortion."""

import math

import cv2
import numpy as np
import pytest
import torch
from conftest import eager_and_compiled, random_scene
from reference_ut import eval3d_render

import splatkit
from splatkit import camera_rays, rasterize_to_pixels_eval3d
from splatkit.cameras import RollingShutterType, look_at


def _pinhole_rays(viewmats, Ks, width, height):
    """Rays of the perfect pinhole in float64, written out: (origins, directions) [C, H, W, 3]."""
    vm, K = viewmats.double(), Ks.double()
    jj, ii = torch.meshgrid(torch.arange(width, dtype=torch.float64) + 0.5,
                            torch.arange(height, dtype=torch.float64) + 0.5, indexing="xy")
    u = (jj[None] - K[:, 0, 2, None, None]) / K[:, 0, 0, None, None]
    v = (ii[None] - K[:, 1, 2, None, None]) / K[:, 1, 1, None, None]
    d = torch.nn.functional.normalize(torch.stack([u, v, torch.ones_like(u)], -1), dim=-1)
    R, t = vm[:, :3, :3], vm[:, :3, 3]
    dw = torch.einsum("cji,chwj->chwi", R, d)
    o = (-R.transpose(1, 2) @ t[..., None])[..., 0]
    return o[:, None, None].expand_as(dw), dw


def _lists(sc, tile_size=16):
    _, _, meta = splatkit.rasterization(**sc, packed=False, tile_size=tile_size)
    return meta["isect_offsets"], meta["flatten_ids"]


def test_camera_rays_of_the_pinhole_match_the_formula():
    sc = random_scene(300, n=8, cameras=2)
    o, d, ok = camera_rays(sc["viewmats"], sc["Ks"], 64, 48)
    o_ref, d_ref = _pinhole_rays(sc["viewmats"], sc["Ks"], 64, 48)
    assert ok.all()
    torch.testing.assert_close(o.double(), o_ref, atol=1e-5, rtol=0)
    torch.testing.assert_close(d.double(), d_ref, atol=1e-6, rtol=0)


def test_distorted_and_fisheye_rays_invert_opencv():
    """OpenCV's undistortPoints (pinhole k1..k6, p1 p2, s1..s4) and fisheye.undistortPoints give
    the same camera directions for the pixel centres."""
    W, H = 40, 30
    K = torch.tensor([[32.0, 0, 20.5], [0, 30.0, 14.0], [0, 0, 1]])
    vm = torch.eye(4)[None]
    px = np.stack(np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5), -1).reshape(-1, 1, 2)
    radial = torch.tensor([[0.08, -0.02, 0.003, 0.01, -0.004, 0.001]])
    tang, prism = torch.tensor([[0.002, -0.003]]), torch.tensor([[0.001, -0.0005, 0.0008, 0.0002]])
    _, d, ok = camera_rays(vm, K[None], W, H, "pinhole", radial, tang, prism)
    dist = np.array([radial[0, 0], radial[0, 1], tang[0, 0], tang[0, 1], radial[0, 2], radial[0, 3], radial[0, 4],
                     radial[0, 5], *prism[0].tolist()], np.float64)
    uv = cv2.undistortPoints(px, K.double().numpy(), dist, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS,
                                                                   100, 1e-12)).reshape(H, W, 2)
    ref = torch.nn.functional.normalize(torch.cat([torch.from_numpy(uv), torch.ones(H, W, 1, dtype=torch.float64)], -1),
                                        dim=-1)
    assert ok.all()
    torch.testing.assert_close(d[0].double(), ref, atol=2e-6, rtol=0)

    kf = torch.tensor([[0.05, -0.01, 0.002, -0.0003]])
    _, d, ok = camera_rays(vm, K[None], W, H, "fisheye", kf)
    uv = cv2.fisheye.undistortPoints(px, K.double().numpy(), kf[0].double().numpy(),
                                     criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))
    uv = torch.from_numpy(uv.reshape(H, W, 2))
    ref = torch.nn.functional.normalize(torch.cat([uv, torch.ones(H, W, 1, dtype=torch.float64)], -1), dim=-1)
    assert ok.all()
    torch.testing.assert_close(d[0].double(), ref, atol=2e-6, rtol=0)


def test_isotropic_gaussian_on_the_axis_is_its_ray_distance():
    """An isotropic Gaussian of scale s at distance z on the optical axis: the response on a
    ray at angle phi off the axis is exp(-(z sin phi)^2 / (2 s^2))."""
    W = H = 33
    f = 30.0
    K = torch.tensor([[[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]]])
    vm = look_at(torch.tensor([0.0, 0.0, 2.0]), torch.zeros(3), up=(0.0, 1.0, 0.0))[None]
    s, z, op = 0.15, 2.0, 0.8
    means, quats = torch.zeros(1, 3), torch.tensor([[0.3, 0.5, -0.2, 0.7]])
    scales, colors = torch.full((1, 3), s), torch.ones(1, 1, 1)
    offsets = torch.zeros(1, 3, 3, dtype=torch.int32)  # tile_size 11: every tile holds entry 0
    offsets.view(-1)[:] = torch.arange(9, dtype=torch.int32)
    flat = torch.zeros(9, dtype=torch.int32)
    img, alpha = rasterize_to_pixels_eval3d(means, quats, scales, colors, torch.tensor([[op]]), vm, K, W, H, 11,
                                            offsets, flat)
    jj, ii = torch.meshgrid(torch.arange(W, dtype=torch.float64) + 0.5, torch.arange(H, dtype=torch.float64) + 0.5,
                            indexing="xy")
    tan2 = ((jj - W / 2) ** 2 + (ii - H / 2) ** 2) / f ** 2
    sin2 = tan2 / (1 + tan2)
    a = op * torch.exp(-z * z * sin2 / (2 * s * s))
    a = torch.where(a >= 1 / 255, a, torch.zeros_like(a))
    torch.testing.assert_close(alpha[0, ..., 0].double(), a, atol=2e-6, rtol=0)
    torch.testing.assert_close(img[0, ..., 0].double(), a, atol=2e-6, rtol=0)


@pytest.mark.parametrize("seed,background", [(310, False), (311, True)])
def test_eval3d_matches_float64_reference_forward_and_gradients(seed, background):
    sc = random_scene(seed, n=60, cameras=2, channels=4)
    offsets, flat = _lists(sc)
    C, N, D = 2, 60, 4
    g = torch.Generator().manual_seed(seed)
    colors = torch.rand(C, N, D, generator=g)
    opac = (sc["opacities"][None] * torch.rand(C, N, generator=g).add(0.5).clamp(max=1.0)).contiguous()
    bg = torch.rand(C, D, generator=g) if background else None
    leaves = {k: v.clone().requires_grad_(True) for k, v in
              dict(means=sc["means"], quats=sc["quats"], scales=sc["scales"], colors=colors, opacities=opac).items()}
    if bg is not None:
        leaves["backgrounds"] = bg.clone().requires_grad_(True)
    img, alpha = rasterize_to_pixels_eval3d(leaves["means"], leaves["quats"], leaves["scales"], leaves["colors"],
                                            leaves["opacities"], sc["viewmats"], sc["Ks"], 64, 48, 16, offsets, flat,
                                            backgrounds=leaves.get("backgrounds"))
    o, d = _pinhole_rays(sc["viewmats"], sc["Ks"], 64, 48)
    ref_leaves = {k: v.detach().double().requires_grad_(True) for k, v in leaves.items()}
    ref_img, ref_alpha = eval3d_render(ref_leaves["means"], ref_leaves["quats"], ref_leaves["scales"],
                                       ref_leaves["opacities"], ref_leaves["colors"], o, d,
                                       torch.ones(C, 48, 64, dtype=torch.bool), offsets, flat, 64, 48, 16,
                                       ref_leaves.get("backgrounds"))
    assert ref_alpha.max() > 0.5 and (ref_alpha > 1e-3).double().mean() > 0.2  # a scene that covers the images
    torch.testing.assert_close(img.double(), ref_img, atol=5e-5, rtol=1e-4)
    torch.testing.assert_close(alpha.double(), ref_alpha, atol=5e-5, rtol=1e-4)
    w = torch.rand(img.shape, generator=g)
    wa = torch.rand(alpha.shape, generator=g)
    ((img * w).sum() + (alpha * wa).sum()).backward()
    ((ref_img * w.double()).sum() + (ref_alpha * wa.double()).sum()).backward()
    for k in leaves:
        got, want = leaves[k].grad.double(), ref_leaves[k].grad
        torch.testing.assert_close(got, want, atol=2e-4 * float(want.abs().max()), rtol=2e-3, msg=k)


def test_rasterization_with_eval3d_renders_depth_and_matches_the_reference():
    """``rasterization(with_eval3d=True)`` with the UT projection (gsplat's 3DGUT): features and
    expected depth as the float64 eval3d reference composites them."""
    sc = random_scene(312, n=50, cameras=2, channels=3)
    img, alpha, meta = splatkit.rasterization(**sc, packed=False, with_ut=True, with_eval3d=True,
                                              render_mode="RGB+ED")
    o, d = _pinhole_rays(sc["viewmats"], sc["Ks"], 64, 48)
    C, N = 2, 50
    feats = torch.cat([sc["colors"][None].expand(C, N, 3), meta["depths"][..., None]], -1)
    ref, ref_a = eval3d_render(sc["means"], sc["quats"], sc["scales"], meta["opacities"], feats, o, d,
                               torch.ones(C, 48, 64, dtype=torch.bool), meta["isect_offsets"], meta["flatten_ids"],
                               64, 48, 16)
    ref = torch.cat([ref[..., :3], ref[..., 3:] / ref_a.clamp(min=1e-10)], -1)
    assert ref_a.max() > 0.5
    torch.testing.assert_close(alpha.double(), ref_a, atol=5e-5, rtol=1e-4)
    torch.testing.assert_close(img.double(), ref, atol=2e-4, rtol=1e-4)


def test_eval3d_arguments_are_checked():
    sc = random_scene(313, n=10, cameras=1)
    offsets, flat = _lists(sc)
    colors = torch.rand(1, 10, 3)
    opac = sc["opacities"][None]
    with pytest.raises(ValueError, match="colors"):
        rasterize_to_pixels_eval3d(sc["means"], sc["quats"], sc["scales"], colors[0], opac, sc["viewmats"], sc["Ks"],
                                   64, 48, 16, offsets, flat)
    with pytest.raises(ValueError, match="camera_model"):
        rasterize_to_pixels_eval3d(sc["means"], sc["quats"], sc["scales"], colors, opac, sc["viewmats"], sc["Ks"],
                                   64, 48, 16, offsets, flat, camera_model="ortho")
    with pytest.raises(ValueError, match="packed"):
        splatkit.rasterization(**sc, with_eval3d=True)


def test_eval3d_split_over_threads_is_deterministic(monkeypatch):
    """On the CPU the pixels run as pieces on threads, each with its own gradient buffers summed
    in a fixed order: the same images bitwise, the same gradients bitwise at one thread count
    and to float rounding across counts."""
    sc = random_scene(314, n=80, cameras=1, channels=3, width=128, height=96)
    offsets, flat = _lists(sc)

    def run(threads):
        monkeypatch.setenv("SPLATKIT_CPU_THREADS", str(threads))
        leaves = [t.clone().requires_grad_(True) for t in (sc["means"], sc["quats"], sc["scales"])]
        colors = sc["colors"][None].clone().requires_grad_(True)
        img, alpha = rasterize_to_pixels_eval3d(*leaves, colors, sc["opacities"][None], sc["viewmats"], sc["Ks"],
                                                128, 96, 16, offsets, flat)
        (img.square().sum() + alpha.sum()).backward()
        return [img.detach(), alpha.detach()] + [t.grad for t in leaves + [colors]]

    one, three, again = run(1), run(3), run(3)
    assert float(one[1].max()) > 0.5
    for a, b, c in zip(one, three, again):
        assert torch.equal(b, c)
    for a, b in zip(one[:2], three[:2]):
        assert torch.equal(a, b)
    for a, b in zip(one[2:], three[2:]):  # (float32 sums of up to 12k pixels' terms, grouped otherwise)
        torch.testing.assert_close(a, b, atol=1e-5 * float(a.abs().max()), rtol=1e-4)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_eval3d_cuda_matches_cpu():
    """The same loop on CUDA (atomics) as on the CPU: images and gradients to float rounding."""
    sc = random_scene(315, n=80, cameras=2, channels=3)
    out = {}
    for dev in ("cpu", "cuda"):
        d = {k: (v.to(dev) if isinstance(v, torch.Tensor) else v) for k, v in sc.items()}
        leaves = {k: d[k].clone().requires_grad_(True) for k in ("means", "quats", "scales", "colors", "opacities")}
        img, alpha, _ = splatkit.rasterization(**{**d, **leaves}, packed=False, with_ut=True, with_eval3d=True,
                                               render_mode="RGB+ED")
        (img.sum() + alpha.sum()).backward()
        out[dev] = [img.detach().cpu(), alpha.detach().cpu()] + [leaves[k].grad.cpu() for k in sorted(leaves)]
    for a, b in zip(out["cpu"], out["cuda"]):
        torch.testing.assert_close(b, a, atol=1e-4 * float(a.abs().max()), rtol=1e-3)


@pytest.mark.parametrize("rs", [RollingShutterType.ROLLING_TOP_TO_BOTTOM, RollingShutterType.ROLLING_RIGHT_TO_LEFT])
def test_rolling_shutter_rays_leave_at_the_read_out_pose(rs):
    """Each row (column) of rays is the global-shutter rays of the pose at its read-out time,
    the poses from scipy's rotation vectors (tests/reference_ut.py)."""
    from reference_ut import shutter_poses, shutter_time

    sc = random_scene(316, n=8, cameras=2)
    W, H = 64, 48
    vrs = sc["viewmats"].clone()
    vrs[:, :3, 3] += torch.tensor([0.05, -0.03, 0.02])
    c, s = math.cos(0.06), math.sin(0.06)
    vrs[:, :3, :3] = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ vrs[:, :3, :3]
    o, d, ok = camera_rays(sc["viewmats"], sc["Ks"], W, H, rolling_shutter=rs, viewmats_rs=vrs)
    assert ok.all()
    jj, ii = torch.meshgrid(torch.arange(W, dtype=torch.float64) + 0.5, torch.arange(H, dtype=torch.float64) + 0.5,
                            indexing="xy")
    t = shutter_time(torch.stack([jj, ii], -1), rs.value, W, H)  # [H, W]
    Rt, tt = shutter_poses(sc["viewmats"].double()[None], vrs.double()[None])(t.expand(1, 2, H, W))
    for cam in range(2):
        vm = torch.eye(4, dtype=torch.float64).repeat(H, W, 1, 1)
        vm[..., :3, :3], vm[..., :3, 3] = Rt[0, cam], tt[0, cam]
        # the global rays of each pixel's own pose
        u = (jj - sc["Ks"][cam, 0, 2]) / sc["Ks"][cam, 0, 0]
        v = (ii - sc["Ks"][cam, 1, 2]) / sc["Ks"][cam, 1, 1]
        dc = torch.nn.functional.normalize(torch.stack([u, v, torch.ones_like(u)], -1), dim=-1)
        R = vm[..., :3, :3]
        want_d = (R.transpose(-1, -2) @ dc[..., None])[..., 0]
        want_o = -(R.transpose(-1, -2) @ vm[..., :3, 3:])[..., 0]
        torch.testing.assert_close(d[cam].double(), want_d, atol=2e-6, rtol=0)
        torch.testing.assert_close(o[cam].double(), want_o, atol=2e-5, rtol=0)
    assert float((o[0, 0, 0] - o[0, -1, -1]).norm()) > 0.03  # the rays really move over the frame


def test_rasterization_with_rolling_shutter_eval3d_matches_the_reference():
    """3DGUT with a rolling shutter: the UT projection bins by read-out poses, the rays leave at
    them; images as the float64 eval3d reference composites along the same poses' rays."""
    from reference_ut import shutter_poses, shutter_time

    sc = random_scene(317, n=50, cameras=1, channels=3)
    W, H = 64, 48
    vrs = sc["viewmats"].clone()
    vrs[:, :3, 3] += torch.tensor([0.08, 0.0, 0.0])
    rs = RollingShutterType.ROLLING_TOP_TO_BOTTOM
    img, alpha, meta = splatkit.rasterization(**sc, packed=False, with_ut=True, with_eval3d=True, rolling_shutter=rs,
                                              viewmats_rs=vrs)
    jj, ii = torch.meshgrid(torch.arange(W, dtype=torch.float64) + 0.5, torch.arange(H, dtype=torch.float64) + 0.5,
                            indexing="xy")
    t = shutter_time(torch.stack([jj, ii], -1), rs.value, W, H)
    Rt, tt = shutter_poses(sc["viewmats"].double()[None], vrs.double()[None])(t.expand(1, 1, H, W))
    K = sc["Ks"][0].double()
    dc = torch.nn.functional.normalize(torch.stack([(jj - K[0, 2]) / K[0, 0], (ii - K[1, 2]) / K[1, 1],
                                                    torch.ones_like(jj)], -1), dim=-1)
    R = Rt[0, 0]
    d = (R.transpose(-1, -2) @ dc[..., None])[..., 0]
    o = -(R.transpose(-1, -2) @ tt[0, 0][..., None])[..., 0]
    ref, ref_a = eval3d_render(sc["means"], sc["quats"], sc["scales"], meta["opacities"],
                               sc["colors"][None].expand(1, 50, 3), o[None], d[None],
                               torch.ones(1, H, W, dtype=torch.bool), meta["isect_offsets"], meta["flatten_ids"], W, H,
                               16)
    assert ref_a.max() > 0.5
    torch.testing.assert_close(alpha.double(), ref_a, atol=5e-5, rtol=1e-4)
    torch.testing.assert_close(img.double(), ref, atol=5e-5, rtol=1e-4)
    still, _, _ = splatkit.rasterization(**sc, packed=False, with_ut=True, with_eval3d=True)
    assert float((still - img).abs().max()) > 0.05  # the motion shows


@pytest.mark.parametrize("reference", ["ANGLE_TO_PIXELDIST", "PIXELDIST_TO_ANGLE"])
def test_ftheta_rays_project_back_to_their_pixels(reference):
    """Each ftheta ray, sent through the float64 forward model (tests/reference_ut.py), lands on
    its pixel centre; gsplat's ftheta render (its tests/test_ftheta.py call) covers the image."""
    from reference_ut import ftheta_point
    from test_projection_ut import ftheta_params

    ft = ftheta_params(reference)
    W, H = 64, 48
    K = torch.tensor([[[40.0, 0, 31.5], [0, 40.0, 23.0], [0, 0, 1]]])
    _, d, ok = camera_rays(torch.eye(4)[None], K, W, H, "ftheta", ftheta_coeffs=ft)
    assert ok.all()
    fwd = ftheta_params("ANGLE_TO_PIXELDIST")  # the forward polynomial evaluated directly
    pt, valid = ftheta_point(d[0].double(), K[0].double(), fwd, W, H, 0.1)
    jj, ii = torch.meshgrid(torch.arange(W, dtype=torch.float64) + 0.5, torch.arange(H, dtype=torch.float64) + 0.5,
                            indexing="xy")
    assert valid.all()
    tol = 2e-3 if reference == "ANGLE_TO_PIXELDIST" else 0.05  # (the backward fit's own error otherwise)
    torch.testing.assert_close(pt, torch.stack([jj, ii], -1), atol=tol, rtol=0)

    sc = random_scene(318, n=60, cameras=2, channels=3)
    img, alpha, _ = splatkit.rasterization(**sc, packed=False, with_ut=True, with_eval3d=True, camera_model="ftheta",
                                           ftheta_coeffs=ft)
    assert img.shape == (2, 48, 64, 3) and torch.isfinite(img).all()
    assert float((alpha > 0.1).double().mean()) > 0.1


def test_flat_gaussians_render_their_disc():
    """A scale of 0 on one axis (a surfel) renders the limit of ever flatter Gaussians, with
    finite gradients (1 / scale alone would give inf / inf and alpha 0.999 from a NaN)."""
    sc = random_scene(320, n=40, cameras=1)
    sc["scales"][:10, 2] = 0.0
    leaves = {k: sc[k].clone().requires_grad_(True) for k in ("means", "quats", "colors")}
    img, alpha, _ = splatkit.rasterization(**{**sc, **leaves}, packed=False, with_ut=True, with_eval3d=True)
    (img.sum() + alpha.sum()).backward()
    assert all(torch.isfinite(t.grad).all() for t in leaves.values())
    sc["scales"][:10, 2] = 1e-6
    thin, thin_alpha, _ = splatkit.rasterization(**sc, packed=False, with_ut=True, with_eval3d=True)
    assert float(alpha.detach().max()) > 0.5
    torch.testing.assert_close(img.detach(), thin, atol=2e-5, rtol=0)
    torch.testing.assert_close(alpha.detach(), thin_alpha, atol=2e-5, rtol=0)


def test_eval3d_through_a_lens_with_invalid_rays_masks_and_batches():
    """A fisheye whose k1 leaves the corners without rays (those pixels show the background, alpha
    0, and pass no gradient), masked tiles, and two batches: against the float64 reference on the
    same rays (their directions are checked against OpenCV above) and per-batch renders."""
    sc = random_scene(321, n=60, cameras=2, channels=3)
    C, N, D = 2, 60, 3
    k = torch.tensor([[-0.3, 0.0, 0.0, 0.0], [-0.3, 0.0, 0.0, 0.0]])
    o, d, ok = camera_rays(sc["viewmats"], sc["Ks"], 64, 48, "fisheye", k)
    assert 100 < int((~ok).sum()) < ok.numel() // 2
    offsets, flat = _lists(sc)
    masks = torch.ones(offsets.shape, dtype=torch.bool)
    masks[0, 1, 1] = masks[1, 0, 2] = False
    g = torch.Generator().manual_seed(321)
    colors = torch.rand(C, N, D, generator=g)
    opac = sc["opacities"][None].expand(C, N).contiguous()
    bg = torch.rand(C, D, generator=g)
    leaves = {k_: v.clone().requires_grad_(True) for k_, v in
              dict(means=sc["means"], quats=sc["quats"], scales=sc["scales"], colors=colors, opacities=opac).items()}
    img, alpha = rasterize_to_pixels_eval3d(leaves["means"], leaves["quats"], leaves["scales"], leaves["colors"],
                                            leaves["opacities"], sc["viewmats"], sc["Ks"], 64, 48, 16, offsets, flat,
                                            backgrounds=bg, masks=masks, camera_model="fisheye", radial_coeffs=k)
    # the reference: masked tiles' lists emptied
    from splatkit.compositing import _masked

    m_off, m_flat = _masked(offsets, flat, masks)
    ref_leaves = {k_: v.detach().double().requires_grad_(True) for k_, v in leaves.items()}
    ref, ref_a = eval3d_render(ref_leaves["means"], ref_leaves["quats"], ref_leaves["scales"],
                               ref_leaves["opacities"], ref_leaves["colors"], o, d, ok, m_off, m_flat, 64, 48, 16, bg)
    assert float(ref_a.detach().max()) > 0.5
    torch.testing.assert_close(img.double(), ref, atol=5e-5, rtol=1e-4)
    torch.testing.assert_close(alpha.double(), ref_a, atol=5e-5, rtol=1e-4)
    assert not alpha[~ok].any() and torch.equal(img[~ok], bg[:, None].expand(C, 48 * 64, D).reshape(C, 48, 64, D)[~ok])
    assert not alpha[0, 16:32, 16:32].any()
    w = torch.rand(img.shape, generator=g)
    (img * w).sum().backward()
    (ref * w.double()).sum().backward()
    for k_ in leaves:
        want = ref_leaves[k_].grad
        torch.testing.assert_close(leaves[k_].grad.double(), want, atol=2e-4 * float(want.abs().max()), rtol=2e-3)

    # two batches: each as rendered alone
    sc2 = random_scene(322, n=60, cameras=2, channels=3)
    both = {k_: torch.stack([sc[k_], sc2[k_]]) for k_ in ("means", "quats", "scales", "opacities", "colors",
                                                          "viewmats", "Ks")}
    img_b, alpha_b, _ = splatkit.rasterization(**both, width=64, height=48, packed=False, with_ut=True,
                                               with_eval3d=True, render_mode="RGB+D")
    for b, one in enumerate((sc, sc2)):
        img_1, alpha_1, _ = splatkit.rasterization(**one, packed=False, with_ut=True, with_eval3d=True,
                                                   render_mode="RGB+D")
        assert torch.equal(img_b[b], img_1) and torch.equal(alpha_b[b], alpha_1)


def test_sh_colours_under_a_rolling_shutter_face_the_mid_frame_camera():
    """gsplat evaluates SH from the mean of the start and end camera centres."""
    from reference import sh_colors

    sc = random_scene(323, n=50, cameras=2, channels=3)
    g = torch.Generator().manual_seed(323)
    shs = torch.randn(50, 4, 3, generator=g) * 0.3
    vrs = sc["viewmats"].clone()
    vrs[:, :3, 3] += torch.tensor([0.5, 0.0, 0.0])
    kw = dict(packed=False, with_ut=True, with_eval3d=True, rolling_shutter=RollingShutterType.ROLLING_TOP_TO_BOTTOM,
              viewmats_rs=vrs)
    img, _, _ = splatkit.rasterization(**{**sc, "colors": shs}, sh_degree=1, **kw)
    mid = 0.5 * (torch.linalg.inv(sc["viewmats"].double())[:, :3, 3] + torch.linalg.inv(vrs.double())[:, :3, 3])
    feats = torch.clamp_min(sh_colors(1, sc["means"].double()[None] - mid[:, None], shs.double()[None]) + 0.5, 0.0)
    want, _, _ = splatkit.rasterization(**{**sc, "colors": feats.float()}, **kw)
    torch.testing.assert_close(img, want, atol=1e-5, rtol=0)
    start = torch.clamp_min(sh_colors(1, sc["means"].double()[None] - torch.linalg.inv(sc["viewmats"].double())[:, None, :3, 3],
                                      shs.double()[None]) + 0.5, 0.0)
    other, _, _ = splatkit.rasterization(**{**sc, "colors": start.float()}, **kw)
    assert float((other - img).abs().max()) > 1e-3  # the start-of-frame centre would differ


def test_a_rolling_shutter_needs_two_rows_or_columns():
    sc = random_scene(324, n=10, cameras=1)
    kw = dict(packed=False, with_ut=True, viewmats_rs=sc["viewmats"].clone())
    with pytest.raises(ValueError, match=r"^height: a rolling shutter reading rows"):
        splatkit.rasterization(**{**sc, "height": 1}, rolling_shutter=RollingShutterType.ROLLING_BOTTOM_TO_TOP, **kw)
    with pytest.raises(ValueError, match=r"^width: a rolling shutter reading columns"):
        camera_rays(sc["viewmats"], sc["Ks"], 1, 48, rolling_shutter=RollingShutterType.ROLLING_LEFT_TO_RIGHT,
                    viewmats_rs=sc["viewmats"].clone())
    img, _, _ = splatkit.rasterization(**{**sc, "height": 1}, rolling_shutter=RollingShutterType.ROLLING_LEFT_TO_RIGHT,
                                       **kw)  # (columns read over 64)
    assert torch.isfinite(img).all()


def test_eval3d_ops_pass_opcheck():
    """The compositing op and its backward op: schema, autograd registration and fake (meta)
    implementations that match the real outputs (what torch.compile traces)."""
    from splatkit.rendering_eval3d import _eval3d_bwd_op, _eval3d_op, _iscl_rot

    sc = random_scene(325, n=30, cameras=2, width=32, height=32)
    offsets, flat = _lists(sc)
    o, d, ok = camera_rays(sc["viewmats"], sc["Ks"], 32, 32)
    utils = ("test_schema", "test_autograd_registration", "test_faketensor")
    for bg in (None, torch.rand(2, 3)):
        args = (sc["means"].requires_grad_(), _iscl_rot(sc["quats"], sc["scales"]).detach(),
                sc["opacities"][None].expand(2, 30).reshape(-1).contiguous(),
                torch.rand(60, 3).requires_grad_(), bg, o.reshape(-1, 3), d.reshape(-1, 3),
                ok.reshape(-1).to(torch.int32), offsets, flat, 32, 32, 16, 2, 30)
        torch.library.opcheck(_eval3d_op.op, args, test_utils=utils)
        render, alphas, last = _eval3d_op.op(*args)
        bwd = tuple(a.detach() if isinstance(a, torch.Tensor) else a for a in args[:10]) + (
            alphas, last, torch.rand_like(render), torch.rand_like(alphas), 32, 32, 16, 2, 30)
        torch.library.opcheck(_eval3d_bwd_op.op, bwd, test_utils=utils)


def test_eval3d_under_torch_compile():
    """3DGUT under torch.compile: the rays, the UT projection and the eval3d compositing are
    registered ops, so the only graph break is rasterization's host read; values and gradients
    equal eager mode's."""
    sc = random_scene(326, n=50, cameras=2, width=32, height=24)
    names = ("means", "quats", "scales", "opacities", "colors")

    def loss_of(*leaves):
        img, alpha, _ = splatkit.rasterization(**{**sc, **dict(zip(names, leaves))}, packed=False, with_ut=True,
                                               with_eval3d=True, render_mode="RGB+ED")
        return img.double().square().sum() + alpha.double().sum()

    results, breaks, _ = eager_and_compiled(loss_of, sc, names)
    assert len(breaks) == 1 and "_local_scalar_dense" in breaks[0], breaks
    assert torch.equal(results[0][0], results[1][0])
    for name, a, b in zip(names, results[0][1], results[1][1]):
        assert torch.equal(a, b), name


def test_renders_past_int32_indexing_are_refused():
    """The kernels index flat buffers with int32: a render whose image or colour buffer would
    exceed 2^31 - 1 values is refused before anything is allocated, naming the argument."""
    sc = random_scene(327, n=20, cameras=2)
    with pytest.raises(ValueError, match=r"^width, height: 2 images x 24000 x 24000 x 4 channels = 4608000000"):
        splatkit.rasterization(**{**sc, "width": 24000, "height": 24000}, render_mode="RGB+D")
    with pytest.raises(ValueError, match=r"^width, height: 2 images x 24000 x 24000 x 4 channels"):
        splatkit.rasterization(**{**sc, "width": 24000, "height": 24000}, packed=False, with_ut=True,
                               with_eval3d=True, render_mode="RGB+ED")
    # the low-level functions check the buffers they would write
    offsets = torch.zeros(2, 1500, 1500, dtype=torch.int32)
    with pytest.raises(ValueError, match=r"^width, height: 2 images x 24000 x 24000 x 3 channels"):
        rasterize_to_pixels_eval3d(sc["means"], sc["quats"], sc["scales"], torch.rand(2, 20, 3),
                                   sc["opacities"][None].expand(2, 20), sc["viewmats"], sc["Ks"], 24000, 24000, 16,
                                   offsets, torch.zeros(0, dtype=torch.int32))
    with pytest.raises(ValueError, match=r"^width, height: 2 images x 24000 x 24000 x 3 channels"):
        splatkit.rasterize_to_pixels(torch.rand(2, 20, 2), torch.rand(2, 20, 3), torch.rand(2, 20, 3),
                                     torch.rand(2, 20), 24000, 24000, 16, offsets, torch.zeros(0, dtype=torch.int32))
