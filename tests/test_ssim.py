"""``fused_ssim`` against a float64 conv2d SSIM written here (values, maps and autograd gradients),
analytic cases (identical and constant images), central finite differences; ``psnr`` against
its formula; bad inputs."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from conftest import devices
from splatkit import losses
from splatkit.kernels import ssim as K
from splatkit.losses import fused_ssim, psnr

C1, C2 = 0.01**2, 0.03**2


def _gauss64() -> torch.Tensor:
    g = torch.tensor([math.exp(-((x - 5) ** 2) / (2 * 1.5**2)) for x in range(11)], dtype=torch.float64)
    return g / g.sum()


def ref_ssim_map(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The classic SSIM map in float64: 11x11 Gaussian window (sigma 1.5), conv2d with zero
    padding 5 per channel, C1 = 0.01**2, C2 = 0.03**2."""
    a, b = a.double(), b.double()
    g = _gauss64().to(a.device)
    ch = a.shape[1]
    win = (g[:, None] * g[None, :]).expand(ch, 1, 11, 11).contiguous()

    def filt(x):
        return F.conv2d(x, win, padding=5, groups=ch)

    mu1, mu2 = filt(a), filt(b)
    s11 = filt(a * a) - mu1 * mu1
    s22 = filt(b * b) - mu2 * mu2
    s12 = filt(a * b) - mu1 * mu2
    return ((2 * mu1 * mu2 + C1) * (2 * s12 + C2)) / ((mu1 * mu1 + mu2 * mu2 + C1) * (s11 + s22 + C2))


def ref_ssim(a, b, padding="same"):
    m = ref_ssim_map(a, b)
    return (m[:, :, 5:-5, 5:-5] if padding == "valid" else m).mean()


def _pair(shape, seed, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(shape, generator=g)
    # a target correlated with a (as a render and its photo are), so SSIM is far from 0
    b = (0.7 * a + 0.3 * torch.rand(shape, generator=g)).clamp(0, 1)
    return a.to(device), b.to(device)


SHAPES = [(1, 3, 32, 32), (2, 1, 23, 17), (1, 3, 11, 40), (3, 3, 16, 19), (1, 1, 5, 7), (2, 3, 1, 13), (1, 2, 9, 1)]
# (shape, padding) pairs: "valid" needs H, W >= 11
CASES = [(s, p) for s in SHAPES for p in ("same", "valid") if p == "same" or min(s[2:]) >= 11]


def test_window_is_the_normalised_gaussian():
    g = _gauss64()
    assert len(K.GAUSS) == 11
    torch.testing.assert_close(torch.tensor(K.GAUSS, dtype=torch.float64), g, atol=3e-8, rtol=0)
    # the float32 values of the window as computed in float32 (exp, then normalised)
    g32 = torch.tensor([math.exp(-((x - 5) ** 2) / (2 * 1.5**2)) for x in range(11)], dtype=torch.float32)
    assert torch.equal(torch.tensor(K.GAUSS, dtype=torch.float32), g32 / g32.sum())


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("shape, padding", CASES)
def test_forward_matches_float64_reference(device, shape, padding):
    a, b = _pair(shape, seed=sum(shape))
    ref = ref_ssim(a, b, padding)
    got = fused_ssim(a.to(device), b.to(device), padding=padding)
    assert got.shape == () and got.dtype == torch.float32 and got.device.type == device
    torch.testing.assert_close(got.cpu().double(), ref, atol=1e-6, rtol=0)
    # the map itself, pixel by pixel (the mean could hide errors that cancel)
    ssim_map, _ = losses._forward(a.to(device).contiguous(), b.to(device).contiguous(), padding == "valid", False)
    torch.testing.assert_close(ssim_map.cpu().double().view(shape), ref_ssim_map(a, b), atol=1e-5, rtol=0)


@pytest.mark.parametrize("padding", ["same", "valid"])
def test_identical_images_give_one(padding):
    a, _ = _pair((2, 3, 24, 21), seed=3)
    assert abs(float(fused_ssim(a, a.clone(), padding)) - 1.0) < 1e-6
    flat = torch.full((1, 1, 13, 12), 0.25)  # no texture: only the C1, C2 terms
    assert abs(float(fused_ssim(flat, flat.clone(), padding)) - 1.0) < 1e-6


@pytest.mark.parametrize("a_val, b_val", [(0.2, 0.7), (0.9, 0.1), (0.0, 0.5)])
def test_constant_images_analytic(a_val, b_val):
    """Constant images a, b: where the window's in-image weight is s, mu = a s, sigma1^2 =
    a^2 s (1 - s), sigma12 = a b s (1 - s); in the interior (s = 1) SSIM is (2ab + C1) / (a^2 + b^2 + C1)."""
    H, W = 17, 14
    img1, img2 = torch.full((1, 1, H, W), a_val), torch.full((1, 1, H, W), b_val)
    g = _gauss64()

    def inside(n):  # per position, the sum of the taps that land in [0, n)
        return torch.tensor([sum(float(g[d]) for d in range(11) if 0 <= i + d - 5 < n) for i in range(n)],
                            dtype=torch.float64)

    s = inside(H)[:, None] * inside(W)[None, :]
    ab, sq = a_val * b_val, a_val**2 + b_val**2
    ssim_map = (2 * ab * s**2 + C1) * (2 * ab * s * (1 - s) + C2) / ((sq * s**2 + C1) * (sq * s * (1 - s) + C2))
    interior = (2 * ab + C1) / (sq + C1)
    # Flat images are float32's worst case (fused-ssim's too): a variance ~0 is E[x^2] - mu^2 of
    # two ~a^2 float32 sums, whose rounding (~1e-8) is then compared with C2 = 9e-4; the window's
    # float32 taps also sum to 1 - 3e-8. Values of few bits (0, 0.5) round nowhere.
    tol = 1e-6 if a_val in (0.0, 0.5) and b_val in (0.0, 0.5) else 2e-4
    assert abs(float(fused_ssim(img1, img2, "valid")) - interior) < tol
    assert abs(float(fused_ssim(img1, img2, "same")) - float(ssim_map.mean())) < tol


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("shape, padding", CASES)
def test_gradient_matches_float64_autograd(device, shape, padding):
    a, b = _pair(shape, seed=7 + sum(shape))
    x = a.clone().to(device).requires_grad_()
    loss = -2.5 * fused_ssim(x, b.to(device), padding) + 1.0  # an upstream gradient other than 1
    loss.backward()
    x64 = a.double().requires_grad_()
    (-2.5 * ref_ssim(x64, b, padding)).backward()
    ref = x64.grad
    assert x.grad.shape == shape and x.grad.dtype == torch.float32
    torch.testing.assert_close(x.grad.cpu().double(), ref, atol=1e-5 * float(ref.abs().max()), rtol=1e-4)


@pytest.mark.parametrize("shape, padding", [((1, 1, 12, 12), "valid"), ((1, 2, 7, 9), "same")])
def test_gradient_matches_central_differences(shape, padding):
    """Every pixel's d(mean SSIM)/d(img1) against (f(x + h) - f(x - h)) / 2h of the float64
    reference (the kernels' float32 forward would drown a small step in rounding)."""
    a, b = _pair(shape, seed=11)
    x = a.clone().requires_grad_()
    fused_ssim(x, b, padding).backward()
    base, h = a.double(), 1e-4
    fd = torch.empty_like(base)
    for i in range(base.numel()):
        e = torch.zeros_like(base).view(-1)
        e[i] = h
        e = e.view(shape)
        fd.view(-1)[i] = (ref_ssim(base + e, b, padding) - ref_ssim(base - e, b, padding)) / (2 * h)
    torch.testing.assert_close(x.grad.double(), fd, atol=1e-5 * float(fd.abs().max()), rtol=1e-4)
    # and on the kernels' own forward, at a step float32 resolves
    h32 = 2e-2
    for i in (0, 5, base.numel() // 2, base.numel() - 1):  # corners, an edge and the middle
        e = torch.zeros(base.numel())
        e[i] = h32
        e = e.view(shape)
        d = (fused_ssim(a + e, b, padding) - fused_ssim(a - e, b, padding)) / (2 * h32)
        assert abs(float(d) - float(fd.view(-1)[i])) < 0.02 * float(fd.abs().max())


def test_img2_gets_no_gradient_and_train_false_still_differentiates():
    a, b = _pair((2, 3, 20, 18), seed=5)
    x, y = a.clone().requires_grad_(), b.clone().requires_grad_()
    s = fused_ssim(x, y, "valid")
    s.backward()
    assert y.grad is None  # the target is a constant, as in fused-ssim
    x2 = a.clone().requires_grad_()
    s2 = fused_ssim(x2, b, "valid", train=False)  # saves nothing; the backward recomputes
    assert torch.equal(s2.detach(), s.detach())
    s2.backward()
    assert torch.equal(x2.grad, x.grad)
    with torch.no_grad():
        assert torch.equal(fused_ssim(a, b, "valid", train=False), s.detach())


def test_layouts_dtypes_and_zero_upstream():
    """gsplat's call (NHWC renders permuted to NCHW: not contiguous), float64 inputs, an upstream
    gradient of zero, and a loss that uses the SSIM twice."""
    a, b = _pair((2, 3, 16, 15), seed=9)
    nhwc = a.permute(0, 2, 3, 1).contiguous().requires_grad_()
    s = fused_ssim(nhwc.permute(0, 3, 1, 2), b.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2), "valid")
    s.backward()
    x = a.clone().requires_grad_()
    fused_ssim(x, b, "valid").backward()
    assert torch.equal(nhwc.grad, x.grad.permute(0, 2, 3, 1))
    x64 = a.double().requires_grad_()
    s64 = fused_ssim(x64, b.double())
    assert s64.dtype == torch.float32 and torch.equal(s64.detach(), fused_ssim(a, b))
    s64.backward()
    assert x64.grad.dtype == torch.float64
    z = a.clone().requires_grad_()
    (0.0 * fused_ssim(z, b)).backward()
    assert torch.count_nonzero(z.grad) == 0
    t = a.clone().requires_grad_()
    (fused_ssim(t, b) + 2.0 * fused_ssim(t, b)).backward()
    x1 = a.clone().requires_grad_()
    fused_ssim(x1, b).backward()
    torch.testing.assert_close(t.grad, 3.0 * x1.grad)


def test_plane_groups_and_cpu_threads_give_the_same_result(monkeypatch):
    """Batches split into several launch groups (forced small here) and CPU launches split over
    one or more threads: each pixel is computed alone, so results are bitwise the same."""
    a, b = _pair((2, 3, 96, 90), seed=13)

    def run():
        x = a.clone().requires_grad_()
        s = fused_ssim(x, b, "valid")
        s.backward()
        return s.detach(), x.grad

    monkeypatch.setenv("SPLATKIT_CPU_THREADS", "1")
    s1, g1 = run()
    monkeypatch.setenv("SPLATKIT_CPU_THREADS", "3")
    s3, g3 = run()
    monkeypatch.setattr(losses, "_MAX_GROUP", 2 * 96 * 90)  # three groups of two planes
    sg, gg = run()
    assert torch.equal(s1, s3) and torch.equal(s1, sg) and torch.equal(g1, g3) and torch.equal(g1, gg)


def test_ops_pass_opcheck():
    from splatkit.losses import _ssim_bwd_op, _ssim_op
    utils = ("test_schema", "test_autograd_registration", "test_faketensor")
    a, b = _pair((1, 2, 12, 13), seed=2)
    for valid in (False, True):
        for train in (False, True):
            torch.library.opcheck(_ssim_op.op, (a.clone().requires_grad_(), b, valid, train), test_utils=utils)
        _, partials = _ssim_op.op(a, b, valid, True)
        torch.library.opcheck(_ssim_bwd_op.op, (a, b, partials, torch.tensor(0.5), valid), test_utils=utils)


def test_under_torch_compile_equals_eager():
    """The SSIM op is a registered custom op (its backward too): torch.compile traces it, and the
    loss and gradient equal eager mode's (the inputs' finiteness check is a graph break)."""
    import torch._dynamo

    a, b = _pair((1, 3, 20, 24), seed=6)

    def loss(x, y):
        return 1.0 - fused_ssim(x, y, padding="valid")

    torch._dynamo.reset()
    out = []
    for fn in (loss, torch.compile(loss, backend="aot_eager")):
        x = a.clone().requires_grad_()
        v = fn(x, b)
        v.backward()
        out.append((v.detach(), x.grad))
    assert torch.equal(out[0][0], out[1][0]) and torch.equal(out[0][1], out[1][1])


def test_psnr_against_formula():
    g = torch.Generator().manual_seed(4)
    a = torch.rand(3, 4, 5, 3, generator=g)
    b = a + 0.05 * torch.randn(3, 4, 5, 3, generator=g)
    b[1] = a[1]
    got = psnr(a, b)
    assert got.shape == (3,)
    for i in range(3):
        mse = sum((float(x) - float(y)) ** 2 for x, y in zip(a[i].flatten(), b[i].flatten())) / a[i].numel()
        want = math.inf if mse == 0 else 10 * math.log10(1.0 / mse)
        assert got[i] == want if mse == 0 else abs(float(got[i]) - want) < 1e-4
    scaled = psnr(255 * a, 255 * b, max_val=255.0)  # the same ratio on a 0..255 scale
    torch.testing.assert_close(scaled[[0, 2]], got[[0, 2]], atol=1e-3, rtol=0)
    x = a[[0, 2]].clone().requires_grad_()  # (an equal pair's +inf has no gradient)
    psnr(x, b[[0, 2]])[0].backward()  # differentiable (plain torch)
    mse0 = (a[0] - b[0]).square().mean()
    want = -10 / math.log(10) / mse0 * 2 * (a[0] - b[0]) / a[0].numel()
    torch.testing.assert_close(x.grad[0], want, atol=1e-5, rtol=1e-4)
    assert torch.count_nonzero(x.grad[1]) == 0


def _bad_calls():
    a = torch.rand(1, 3, 16, 16)
    nan = a.clone()
    nan[0, 1, 2, 3] = float("nan")
    inf = a.clone()
    inf[0, 0, 0, 0] = float("inf")
    return [
        ("img1", lambda: fused_ssim(a[0], a[0])),  # [C, H, W]: fused-ssim takes 4-D only
        ("img2", lambda: fused_ssim(a, a[:, :2])),
        ("img1", lambda: fused_ssim((a * 255).to(torch.uint8), a)),
        ("img2", lambda: fused_ssim(a, a.to(torch.int32))),
        ("img1", lambda: fused_ssim(nan, a)),
        ("img2", lambda: fused_ssim(a, inf)),
        ("img1", lambda: fused_ssim(a[:, :, :10], a[:, :, :10], "valid")),
        ("img1", lambda: fused_ssim(a[:0], a[:0])),
        ("img1", lambda: fused_ssim(a.numpy(), a)),
        ("padding", lambda: fused_ssim(a, a, "full")),
        ("train", lambda: fused_ssim(a, a, train=1)),
        ("img2", lambda: psnr(a, a[0])),
        ("img1", lambda: psnr(torch.tensor(1.0), torch.tensor(1.0))),
        ("img1", lambda: psnr(a.long(), a.long())),
        ("img2", lambda: psnr(a, inf)),
        ("max_val", lambda: psnr(a, a, max_val=0.0)),
        ("max_val", lambda: psnr(a, a, max_val=float("nan"))),
    ]


@pytest.mark.parametrize("i", range(len(_bad_calls())))
def test_bad_inputs_raise_value_error_naming_the_argument(i):
    name, call = _bad_calls()[i]
    with pytest.raises(ValueError, match=f"^{name}:"):
        call()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_devices_must_match():
    a = torch.rand(1, 3, 16, 16)
    with pytest.raises(ValueError, match="img"):
        fused_ssim(a, a.cuda())
