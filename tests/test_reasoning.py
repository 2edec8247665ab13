"""G_theta (splatkit.models.reasoning): priors at initialisation, bounds, gradients, ablation."""

import math

import pytest
import torch

from splatkit.geometry import local_geometry
from splatkit.models.reasoning import Gaussians, GeometricReasoning, quat_multiply


def cloud(seed=0, n=600):
    g = torch.Generator().manual_seed(seed)
    uv = torch.rand(n, 2, generator=g)
    pts = torch.stack([uv[:, 0], uv[:, 1], 0.2 * torch.sin(3 * uv[:, 0])], 1)  # a curved sheet
    feats = torch.randn(n, 8, generator=g)
    return pts, feats


def brute_spacing(pts):
    d2 = torch.cdist(pts.double(), pts.double()) ** 2
    d2.fill_diagonal_(math.inf)
    return d2.topk(3, dim=1, largest=False).values.mean(1).sqrt()


def test_untrained_module_returns_geometric_prior():
    pts, feats = cloud()
    model = GeometricReasoning(8, hidden_channels=32, k=12, init_opacity=0.1)
    out = model(pts, feats)
    assert isinstance(out, Gaussians)
    n = pts.shape[0]
    assert out.means.shape == (n, 3) and out.quats.shape == (n, 4)
    assert out.scales.shape == (n, 3) and out.opacities.shape == (n,)
    torch.testing.assert_close(out.means, pts)
    torch.testing.assert_close(out.opacities, torch.full((n,), 0.1))
    # isotropic scales at the 3DGS initial scale (RMS distance to the 3 nearest other points)
    ref = brute_spacing(pts).float()
    torch.testing.assert_close(out.scales, ref[:, None].expand(n, 3), atol=1e-6, rtol=1e-5)
    # rotation = the PCA frame of the neighbourhood
    geo = local_geometry(pts, 12)
    torch.testing.assert_close(out.quats, geo.frames, atol=1e-6, rtol=0)


def test_outputs_bounded_for_any_weights():
    pts, feats = cloud(1)
    model = GeometricReasoning(8, hidden_channels=16, k=8, offset_scale=0.5, scale_range=4.0)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, 30.0)  # saturate every activation
    geo = local_geometry(pts, 8)
    out = model(pts, feats * 10, geometry=geo)
    sp = geo.spacing[:, None]
    assert torch.all((out.means - pts).abs() <= 0.5 * sp * (1 + 1e-5) + 1e-7)
    assert torch.all(out.scales >= sp / 4.0 * (1 - 1e-5)) and torch.all(out.scales <= sp * 4.0 * (1 + 1e-5))
    assert torch.all((out.opacities >= 0) & (out.opacities <= 1))
    torch.testing.assert_close(out.quats.norm(dim=1), torch.ones(len(pts)), atol=1e-5, rtol=0)
    assert torch.isfinite(out.means).all() and torch.isfinite(out.quats).all()


def test_absolute_scale_clamp():
    pts, feats = cloud(2)
    model = GeometricReasoning(8, k=8, min_scale=0.02, max_scale=0.03)
    out = model(pts, feats)
    assert torch.all(out.scales >= 0.02) and torch.all(out.scales <= 0.03)


def test_gradients_reach_features_and_weights_and_it_learns():
    pts, feats = cloud(3, n=300)
    feats.requires_grad_(True)
    model = GeometricReasoning(8, hidden_channels=32, k=8)
    geo = local_geometry(pts, 8)
    target = (feats.detach()[:, 0] > 0).float() * 0.6 + 0.2  # opacity driven by a feature
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    for step in range(60):
        out = model(pts, feats, geometry=geo)
        loss = ((out.opacities - target) ** 2).mean() + ((out.scales - 0.02) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        if step == 0:
            head = model.mlp[-1]
            assert head.weight.grad.abs().sum() > 0  # zero-initialised head: features get gradient later
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.2 * losses[0]
    assert feats.grad.abs().sum() > 0


def test_means_carry_gradient_to_points():
    pts, feats = cloud(4, n=200)
    pts = pts.clone().requires_grad_(True)
    model = GeometricReasoning(8, k=8)
    out = model(pts, feats)
    out.means.sum().backward()
    torch.testing.assert_close(pts.grad, torch.ones_like(pts))


def test_no_reasoned_geometry_ablation():
    pts, feats = cloud(5)
    model = GeometricReasoning(8, reasoned_geometry=False)
    assert len(list(model.parameters())) == 0
    out = model(pts, feats)
    n = len(pts)
    assert torch.equal(out.means, pts)
    assert torch.equal(out.opacities, torch.ones(n))
    assert torch.equal(out.scales, torch.full((n, 3), 0.001))
    assert torch.equal(out.quats, torch.tensor([[1.0, 0.0, 0.0, 0.0]]).expand(n, 4))


def test_direct_rotation_and_batched_spacing():
    pts, feats = cloud(6, n=400)
    # second cloud: the same sheet scaled by 3, so its spacing (and initial scales) is 3x larger
    pts2 = torch.cat([pts, pts * 3.0])
    feats2 = torch.cat([feats, feats])
    model = GeometricReasoning(8, k=8, use_pca_frame=False)
    out = model(pts2, feats2, offsets=torch.tensor([400, 800]))
    assert torch.equal(out.quats, torch.tensor([[1.0, 0.0, 0.0, 0.0]]).expand(800, 4))
    torch.testing.assert_close(out.scales[400:], 3.0 * out.scales[:400], rtol=1e-4, atol=1e-6)


def test_batched_clouds_are_independent_of_each_other():
    """A cloud's Gaussians are the same alone and batched with another cloud of different density."""
    pts, feats = cloud(11, n=300)
    other, ofeats = cloud(12, n=200)
    other = other * 10.0  # 10x the spacing: would shift a batch-wide mean log spacing
    model = GeometricReasoning(8, k=8)
    with torch.no_grad():  # a trained-like head, so the geometry descriptor reaches the outputs
        for p in model.parameters():
            p.normal_(0.0, 0.3)
    alone = model(pts, feats)
    batched = model(torch.cat([pts, other]), torch.cat([feats, ofeats]), offsets=torch.tensor([300, 500]))
    for a, b in zip(alone, batched):
        torch.testing.assert_close(b[:300], a, atol=1e-5, rtol=1e-5)


def test_quat_multiply_composes_rotations():
    g = torch.Generator().manual_seed(7)
    a = torch.nn.functional.normalize(torch.randn(50, 4, generator=g), dim=1)
    b = torch.nn.functional.normalize(torch.randn(50, 4, generator=g), dim=1)

    def mat(q):
        w, x, y, z = q.unbind(-1)
        return torch.stack([
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1).reshape(-1, 3, 3)

    torch.testing.assert_close(mat(quat_multiply(a, b)), mat(a) @ mat(b), atol=1e-5, rtol=0)


def test_bad_input():
    pts, feats = cloud(8, n=50)
    model = GeometricReasoning(8, k=8)
    with pytest.raises(ValueError, match="features"):
        model(pts, feats[:, :4])
    with pytest.raises(ValueError, match="points"):
        model(pts[:, :2], feats)
    with pytest.raises(ValueError, match="init_opacity"):
        GeometricReasoning(8, init_opacity=1.0)
    with pytest.raises(ValueError, match="scale_range"):
        GeometricReasoning(8, scale_range=1.0)


def test_feeds_the_rasterizer():
    rendering = pytest.importorskip("splatkit.rendering")
    pts, feats = cloud(9, n=300)
    model = GeometricReasoning(8, k=8, init_opacity=0.5)
    g = model(pts - torch.tensor([0.5, 0.5, 0.0]), feats)
    view = torch.eye(4)
    view[2, 3] = 2.0  # camera 2 units behind the sheet, looking along +z
    K = torch.tensor([[40.0, 0, 16], [0, 40.0, 16], [0, 0, 1]])
    colors, alphas, _ = rendering.rasterization(
        g.means, g.quats, g.scales, g.opacities, feats, view[None], K[None], 32, 32, render_mode="RGB+ED"
    )
    assert colors.shape == (1, 32, 32, 9) and alphas.shape == (1, 32, 32, 1)
    assert alphas[0, 12:20, 12:20].min() > 0.75  # the sheet covers the image centre
    centre_depth = colors[0, 16, 16, -1].detach()
    assert 1.7 < float(centre_depth) < 2.4


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_forward_matches_cpu():
    pts, feats = cloud(10)
    model = GeometricReasoning(8, k=8)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, 0.3)
    out_cpu = model(pts, feats)
    out_gpu = model.cuda()(pts.cuda(), feats.cuda())
    for a, b in zip(out_cpu, out_gpu):
        assert b.is_cuda
        torch.testing.assert_close(b.cpu(), a, atol=1e-4, rtol=1e-4)
