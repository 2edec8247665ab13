"""world_to_cam and proj (gsplat's two halves of the projection) against gsplat 1.5.3's own PyTorch
implementation in float64, forward and gradients, and against splatkit's fused projection."""

from __future__ import annotations

import pytest
import torch

import splatkit
from conftest import devices
from gsplat.cuda._torch_impl import _fisheye_proj, _ortho_proj, _persp_proj, _world_to_cam

REFS = {"pinhole": _persp_proj, "ortho": _ortho_proj, "fisheye": _fisheye_proj}
W, H = 320, 240


def _scene(n=300, cameras=3, batch=(), seed=0):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(*batch, n, 3, generator=g) * torch.tensor([1.2, 1.0, 0.6]) + torch.tensor([0, 0, 3.0])
    # some far off the optical axis (the pinhole's clamped Jacobian) and some near it (the fisheye's series)
    means[..., :20, :2] *= 4.0
    means[..., 20:40, :2] *= 0.01
    quats = torch.randn(*batch, n, 4, generator=g)
    scales = torch.rand(*batch, n, 3, generator=g) * 0.2 + 0.02
    covars, _ = splatkit.quat_scale_to_covar_preci(quats, scales)
    viewmats = torch.eye(4).repeat(*batch, cameras, 1, 1)
    viewmats[..., :3, 3] = torch.randn(*batch, cameras, 3, generator=g) * 0.2
    Ks = torch.tensor([[300.0, 0, 150], [0, 310, 125], [0, 0, 1]]).repeat(*batch, cameras, 1, 1)
    return means, covars, viewmats, Ks


@pytest.mark.parametrize("batch", [(), (2,)])
def test_world_to_cam_matches_gsplat(batch):
    means, covars, viewmats, _ = _scene(batch=batch)
    m, c = splatkit.world_to_cam(means, covars, viewmats)
    rm, rc = _world_to_cam(means.double(), covars.double(), viewmats.double())
    assert m.shape == batch + (3, 300, 3) and c.shape == batch + (3, 300, 3, 3)
    torch.testing.assert_close(m.double(), rm, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(c.double(), rc, rtol=1e-6, atol=1e-7)
    m64, c64 = splatkit.world_to_cam(means.double(), covars.double(), viewmats.double())  # any float dtype, as gsplat's
    torch.testing.assert_close(m64, rm, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(c64, rc, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("batch", [(), (2,)])
@pytest.mark.parametrize("camera_model", ["pinhole", "ortho", "fisheye"])
def test_proj_matches_gsplat_forward_and_gradients(camera_model, batch, device):
    means, covars, viewmats, Ks = _scene(batch=batch)
    mc, cc = _world_to_cam(means.double(), covars.double(), viewmats.double())
    m = mc.float().to(device).requires_grad_(True)
    c = cc.float().to(device).requires_grad_(True)
    m2, c2 = splatkit.proj(m, c, Ks.to(device), W, H, camera_model)
    m2, c2 = m2.cpu(), c2.cpu()
    assert m2.shape == batch + (3, 300, 2) and c2.shape == batch + (3, 300, 2, 2)
    md, cd = mc.clone().requires_grad_(True), cc.clone().requires_grad_(True)
    r2, rc2 = REFS[camera_model](md, cd, Ks.double(), W, H)
    torch.testing.assert_close(m2.double(), r2, rtol=1e-5, atol=1e-3)  # pixels
    torch.testing.assert_close(c2.double(), rc2, rtol=1e-4, atol=1e-3)  # pixels^2
    g = torch.Generator().manual_seed(1)
    w1, w2 = torch.randn(m2.shape, generator=g), torch.randn(c2.shape, generator=g)
    ((m2 * w1).sum() + (c2 * w2).sum()).backward()
    ((r2 * w1.double()).sum() + (rc2 * w2.double()).sum()).backward()
    for got, want in ((m.grad, md.grad), (c.grad, cd.grad)):  # entry by entry (each Gaussian's gradient)
        got, want = got.cpu().double().flatten(-2 if got.dim() > m.dim() else -1), want.flatten(-2 if want.dim() > m.dim() else -1)
        err = (got - want).norm(dim=-1)
        assert (err <= 1e-4 * want.norm(dim=-1) + 1e-6 * want.norm(dim=-1).max()).all(), err.max()


def test_proj_gradients_match_finite_differences():
    """float32 kernels against central differences of the float64 reference, through both outputs,
    at a few entries, including ones whose pinhole Jacobian is clamped (the clamp passes no gradient
    to x / z) and one in the fisheye's near-axis series."""
    means, covars, viewmats, Ks = _scene(n=40, cameras=1)
    mc, cc = _world_to_cam(means.double(), covars.double(), viewmats.double())
    g = torch.Generator().manual_seed(2)
    for camera_model in ("pinhole", "fisheye"):
        m, c = mc.float().requires_grad_(True), cc.float().requires_grad_(True)
        m2, c2 = splatkit.proj(m, c, Ks, W, H, camera_model)
        w1, w2 = torch.randn(m2.shape, generator=g).double(), torch.randn(c2.shape, generator=g).double()
        ((m2 * w1.float()).sum() + (c2 * w2.float()).sum()).backward()

        def f(x, y):
            a, b = REFS[camera_model](x, y, Ks.double(), W, H)
            return (a * w1).sum() + (b * w2).sum()

        for idx in (0, 5, 25):  # 0 and 5 lie far off the axis (clamped), 25 near it
            for k in range(3):
                d = torch.zeros_like(mc)
                d[0, idx, k] = 1e-6
                fd = (f(mc + d, cc) - f(mc - d, cc)) / 2e-6
                assert abs(m.grad[0, idx, k].item() - fd.item()) <= 1e-3 * (1 + abs(fd.item())), (camera_model, idx, k)
            for a, b in ((0, 0), (0, 2), (1, 2), (2, 2)):
                d = torch.zeros_like(cc)
                d[0, idx, a, b] = 1e-6
                fd = (f(mc, cc + d) - f(mc, cc - d)) / 2e-6
                assert abs(c.grad[0, idx, a, b].item() - fd.item()) <= 1e-3 * (1 + abs(fd.item())), (camera_model, idx, a, b)


def test_proj_fisheye_on_the_axis_behind_the_camera_stays_finite():
    """(0, 0, z <= 0) has no azimuth: the values and gradients stay finite, as gsplat's (whose
    1e-7 eps does the same), instead of 0 / 0."""
    m = torch.tensor([[[0.0, 0, -1], [0, 0, 0], [1e-30, 0, -1]]]).requires_grad_(True)
    c = (torch.eye(3) * 0.01).expand(1, 3, 3, 3).contiguous().requires_grad_(True)
    Ks = torch.tensor([[[300.0, 0, 160], [0, 300, 120], [0, 0, 1]]])
    m2, c2 = splatkit.proj(m, c, Ks, W, H, "fisheye")
    (m2.sum() + c2.sum()).backward()
    assert torch.isfinite(m2).all() and torch.isfinite(c2).all()
    assert torch.isfinite(m.grad).all() and torch.isfinite(c.grad).all()
    torch.testing.assert_close(m2, torch.tensor([[[160.0, 120.0]] * 3]))  # the principal point, as gsplat's


def test_proj_agrees_with_the_fused_projection():
    """proj(world_to_cam(...)) gives the fused projection's means2d, and its covars2d dilated by
    eps2d give the fused conics (their inverse)."""
    means, covars, viewmats, Ks = _scene(n=200, cameras=2)
    quats = torch.randn(200, 4, generator=torch.Generator().manual_seed(3))
    scales = torch.rand(200, 3, generator=torch.Generator().manual_seed(4)) * 0.1 + 0.02
    covars, _ = splatkit.quat_scale_to_covar_preci(quats, scales)
    radii, means2d, _, conics, _ = splatkit.fully_fused_projection(means, None, quats, scales, viewmats, Ks, W, H)
    m2, c2 = splatkit.proj(*splatkit.world_to_cam(means, covars, viewmats), Ks, W, H)
    vis = (radii > 0).all(-1)
    assert vis.sum() > 100
    torch.testing.assert_close(m2[vis], means2d[vis], rtol=1e-5, atol=1e-3)
    dil = c2 + 0.3 * torch.eye(2)
    inv = torch.linalg.inv(dil.double())
    torch.testing.assert_close(torch.stack([inv[..., 0, 0], inv[..., 0, 1], inv[..., 1, 1]], -1)[vis],
                               conics[vis].double(), rtol=1e-4, atol=1e-6)


def test_proj_and_world_to_cam_name_bad_arguments():
    means, covars, viewmats, Ks = _scene(n=10, cameras=2)
    mc, cc = splatkit.world_to_cam(means, covars, viewmats)
    with pytest.raises(ValueError, match="ftheta"):
        splatkit.proj(mc, cc, Ks, W, H, "ftheta")
    with pytest.raises(ValueError, match="camera_model"):
        splatkit.proj(mc, cc, Ks, W, H, "spherical")
    with pytest.raises(ValueError, match="covars"):
        splatkit.proj(mc, cc[:, :5], Ks, W, H)
    with pytest.raises(ValueError, match="Ks"):
        splatkit.proj(mc, cc, Ks[:1], W, H)
    with pytest.raises(ValueError, match="width"):
        splatkit.proj(mc, cc, Ks, 0, H)
    with pytest.raises(ValueError, match="viewmats"):
        splatkit.world_to_cam(means, covars, viewmats[..., :3, :])
    with pytest.raises(ValueError, match="covars"):
        splatkit.world_to_cam(means, covars[:3], viewmats)
    with pytest.raises(ValueError, match="viewmats"):
        splatkit.world_to_cam(means, covars, viewmats.double())
    with pytest.raises(ValueError, match="means"):
        splatkit.proj(mc.double(), cc, Ks, W, H)
    empty2d, emptycov = splatkit.proj(mc[:, :0], cc[:, :0], Ks, W, H)
    assert empty2d.shape == (2, 0, 2) and emptycov.shape == (2, 0, 2, 2)
