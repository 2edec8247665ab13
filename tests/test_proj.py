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
    for got, want in ((m.grad, md.grad), (c.grad, cd.grad)):
        scale = want.abs().max()
        assert ((got.cpu().double() - want).abs().max() / scale).item() < 1e-5


def test_proj_gradients_match_finite_differences():
    """float32 kernels against central differences of the float64 reference, at a few entries,
    including one whose pinhole Jacobian is clamped (the clamp passes no gradient to x / z)."""
    means, covars, viewmats, Ks = _scene(n=40, cameras=1)
    mc, cc = _world_to_cam(means.double(), covars.double(), viewmats.double())
    for camera_model in ("pinhole", "fisheye"):
        m = mc.float().requires_grad_(True)
        m2, c2 = splatkit.proj(m, cc.float(), Ks, W, H, camera_model)
        w = torch.randn(c2.shape, generator=torch.Generator().manual_seed(2)).double()
        (c2 * w.float()).sum().backward()
        for idx in (0, 5, 25):  # 0 and 5 lie far off the axis, 25 near it
            for k in range(3):
                d = torch.zeros_like(mc)
                d[0, idx, k] = 1e-6
                f = lambda x: (REFS[camera_model](x, cc, Ks.double(), W, H)[1] * w).sum()  # noqa: E731
                fd = (f(mc + d) - f(mc - d)) / 2e-6
                assert abs(m.grad[0, idx, k].item() - fd.item()) <= 1e-3 * (1 + abs(fd.item())), (camera_model, idx, k)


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
    empty2d, emptycov = splatkit.proj(mc[:, :0], cc[:, :0], Ks, W, H)
    assert empty2d.shape == (2, 0, 2) and emptycov.shape == (2, 0, 2, 2)
