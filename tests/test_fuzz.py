"""Property-based fuzzing of the public functions (hypothesis, a bounded and derandomised example
count so that CI is deterministic).

Every call either raises a ``ValueError`` / ``TypeError`` whose message names the argument at
fault, or returns a finite result equal to an independent reference (the float64 rasterizer in
``reference.py``, brute-force kNN, a numpy voxel grid).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import reference as ref  # noqa: E402
from conftest import front_scene  # noqa: E402
import splatkit  # noqa: E402

FUZZ = settings(max_examples=150, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _look_at(eye: np.ndarray, target: np.ndarray) -> torch.Tensor:
    from splatkit.cameras import look_at

    return look_at(torch.tensor(eye, dtype=torch.float64), torch.tensor(target, dtype=torch.float64), (0.0, 0.0, 1.0))


@st.composite
def scenes(draw):
    """Valid inputs for ``rasterization`` with awkward values: tiny and huge scales, unnormalised
    and near-zero quaternions, opacities at the culling threshold, Gaussians behind the camera."""
    n = draw(st.integers(0, 40))
    c = draw(st.integers(1, 3))
    w, h = draw(st.integers(1, 48)), draw(st.integers(1, 48))
    d = draw(st.integers(1, 5))
    seed = draw(st.integers(0, 2**31 - 1))
    g = torch.Generator().manual_seed(seed)
    spread = draw(st.sampled_from([0.05, 0.5, 2.0]))
    means = torch.randn(n, 3, generator=g) * spread
    quats = torch.randn(n, 4, generator=g) * draw(st.sampled_from([1e-3, 1.0, 100.0]))
    log_s = torch.rand(n, 3, generator=g) * draw(st.sampled_from([1.0, 4.0, 9.0])) - draw(st.sampled_from([2.0, 4.0, 6.0]))
    scales = torch.exp(log_s)
    opac = torch.rand(n, generator=g)
    if n and draw(st.booleans()):
        opac[0] = 1.0 / 255.0
    viewmats, Ks = [], []
    for k in range(c):
        eye = np.array([2.5 * math.cos(k + 0.3), 2.5 * math.sin(k + 0.3), 0.8 + 0.2 * k]) * draw(st.sampled_from([0.3, 1.0]))
        viewmats.append(_look_at(eye, np.zeros(3)).float())
        f = draw(st.floats(0.3, 3.0)) * max(w, h)
        Ks.append(torch.tensor([[f, 0, w * draw(st.floats(0.2, 0.8))], [0, f, h * draw(st.floats(0.2, 0.8))], [0, 0, 1]]))
    sh = draw(st.sampled_from([None, None, 0, 1, 3]))
    if sh is None:
        colors = torch.rand((n, d) if draw(st.booleans()) else (c, n, d), generator=g)
    else:
        colors = torch.randn(n, (sh + 1) ** 2, 3, generator=g) * 0.3
    d_out = 3 if sh is not None else d
    return dict(
        means=means, quats=quats, scales=scales, opacities=opac, colors=colors,
        viewmats=torch.stack(viewmats), Ks=torch.stack(Ks), width=w, height=h, sh_degree=sh,
        tile_size=draw(st.sampled_from([1, 4, 8, 16, 32])),
        near_plane=draw(st.sampled_from([0.01, 0.5])), eps2d=draw(st.sampled_from([0.0, 0.3, 2.0])),
        radius_clip=draw(st.sampled_from([0.0, 0.0, 1.5])),
        render_mode=draw(st.sampled_from(["RGB", "RGB+D", "RGB+ED", "D", "ED"])),
        rasterize_mode=draw(st.sampled_from(["classic", "antialiased"])),
        backgrounds=torch.rand(c, d_out, generator=g) if draw(st.booleans()) else None,
        packed=draw(st.booleans()),
    )


def _compare(out: torch.Tensor, want: torch.Tensor, scale: float, slack: float = 0.0) -> None:
    """Equal up to float32 rounding, allowing the rare pixel (1% of them, at least one) that a
    threshold (alpha >= 1/255, T > 1e-4, a tile boundary) decides differently in float32 and
    float64, and ``slack`` on every value (Gaussians placed on a threshold on purpose, which
    either side may keep). ``out`` [..., H, W, X]."""
    diff = (out.detach().double() - want).abs() / scale
    assert torch.isfinite(out).all()
    if diff.numel():
        off = (diff > 1e-4 + slack).reshape(-1, diff.shape[-1]).any(-1)  # per pixel
        assert int(off.sum()) <= max(1, 0.01 * off.numel()), float(diff.max())
        assert float(diff.max()) < 0.05 + slack


@FUZZ
@given(scenes())
def test_rasterization_is_finite_and_matches_reference(sc):
    leaves = {k: (v.clone().requires_grad_() if k in ("means", "quats", "scales", "opacities", "colors") else v)
              for k, v in sc.items()}
    img, alpha, meta = splatkit.rasterization(**leaves)
    kw = {k: v for k, v in sc.items() if k != "packed"}
    r_img, r_alpha, pr = ref.render(**kw)
    assert img.shape == r_img.shape and alpha.shape == r_alpha.shape
    assert not meta["radii"].numel() or int(meta["radii"].min()) >= 0
    # a Gaussian of opacity 1/255 sits on the alpha threshold: float32 and float64 may each keep
    # or drop it, which moves a value by at most its alpha (1/255) times the transmittance
    slack = float((sc["opacities"] - 1.0 / 255.0).abs().lt(1e-6).sum()) / 255.0
    if sc["eps2d"] == 0.0:  # no dilation: sub-pixel needles whose exponent float32 resolves to ~1e-3
        slack += 1e-2
    _compare(alpha, r_alpha, 1.0, slack)
    n_feat = 0 if sc["render_mode"] in ("D", "ED") else r_img.shape[-1] - (1 if "+" in sc["render_mode"] else 0)
    scale = 1.0 + float(sc["colors"].abs().max()) if sc["colors"].numel() else 1.0
    _compare(img[..., :n_feat], r_img[..., :n_feat], scale, slack)
    if n_feat < r_img.shape[-1]:  # the depth channel, relative to the scene's depth range
        depth_scale = 1.0 + float(pr["depths"].abs().max()) if pr["depths"].numel() else 1.0
        if sc["render_mode"].endswith("ED"):  # D / alpha is ill-conditioned where alpha is tiny
            keep = r_alpha > 1e-2
            _compare(img[..., n_feat:][keep][:, None], r_img[..., n_feat:][keep][:, None], depth_scale)
        else:
            _compare(img[..., n_feat:], r_img[..., n_feat:], depth_scale)
    (img.square().sum() + alpha.sum()).backward()
    for k in ("means", "quats", "scales", "opacities", "colors"):  # None: the output does not depend on it
        assert leaves[k].grad is None or torch.isfinite(leaves[k].grad).all(), k


# ------------------------------------------------------------------------------------------------
# bad inputs: one argument broken at a time


_ARGS = ("means", "quats", "scales", "opacities", "colors", "viewmats", "Ks")


def _valid_call():
    return front_scene(12)


@st.composite
def broken_calls(draw):
    kw = _valid_call()
    name = draw(st.sampled_from(_ARGS + ("width", "height", "tile_size", "eps2d", "near_plane", "render_mode",
                                         "sh_degree", "backgrounds")))
    how = draw(st.sampled_from(["shape", "dtype", "nan", "inf", "type", "drop_dim"]))
    if name in ("width", "height", "tile_size"):
        kw[name] = draw(st.sampled_from([0, -3, 2.5, "16", None, True]))
    elif name in ("eps2d", "near_plane"):
        kw[name] = draw(st.sampled_from([float("nan"), "a", None] + ([-1.0] if name == "eps2d" else [float("inf")])))
    elif name == "render_mode":
        kw[name] = draw(st.sampled_from(["rgb", "RGB+X", "", 3]))
    elif name == "sh_degree":
        kw[name] = draw(st.sampled_from([5, -1, 1.5]))
    elif name == "backgrounds":
        kw[name] = torch.rand(draw(st.sampled_from([(2, 3), (1, 4), (3,)])))
    else:
        t = kw[name]
        if how == "shape":  # colours take any width D: break their N instead
            grow = draw(st.integers(1, 3))
            shape = (t.shape[0] + grow, *t.shape[1:]) if name == "colors" else (*t.shape[:-1], t.shape[-1] + grow)
            kw[name] = torch.zeros(shape)
        elif how == "dtype":
            kw[name] = t.to(draw(st.sampled_from([torch.float64, torch.int32, torch.float16])))
        elif how in ("nan", "inf"):
            t = t.clone()
            t.view(-1)[draw(st.integers(0, t.numel() - 1))] = float(how)
            kw[name] = t
        elif how == "type":
            kw[name] = t.numpy() if draw(st.booleans()) else t.tolist()
        else:
            kw[name] = t.reshape(-1)
    return name, kw


@FUZZ
@given(broken_calls())
def test_bad_input_raises_an_error_naming_the_argument(case):
    name, kw = case
    with pytest.raises((ValueError, TypeError)) as e:
        splatkit.rasterization(**kw)
    assert str(e.value).startswith(name), str(e.value)


# ------------------------------------------------------------------------------------------------
# geometry: kNN against brute force, voxel downsampling against a numpy grid


@st.composite
def clouds(draw):
    """Point clouds with duplicates, lattices, planes, far outliers and mixed scales."""
    n = draw(st.integers(1, 400))
    seed = draw(st.integers(0, 2**31 - 1))
    g = torch.Generator().manual_seed(seed)
    kind = draw(st.sampled_from(["uniform", "lattice", "plane", "clustered", "duplicates"]))
    scale = draw(st.sampled_from([1e-6, 1e-2, 1.0, 1e3, 1e6]))
    if kind == "uniform":
        p = torch.rand(n, 3, generator=g)
    elif kind == "lattice":
        p = torch.randint(0, 5, (n, 3), generator=g).float()
    elif kind == "plane":
        p = torch.rand(n, 3, generator=g) * torch.tensor([1.0, 1.0, 0.0])
    elif kind == "clustered":
        p = torch.randn(n, 3, generator=g) * torch.where(torch.rand(n, 1, generator=g) < 0.5, 1e-3, 1.0)
    else:
        p = torch.rand(max(1, n // 10), 3, generator=g)[torch.randint(0, max(1, n // 10), (n,), generator=g)]
    offset = draw(st.sampled_from([0.0, 10.0, -1e3]))
    return p * scale + offset * scale, draw(st.integers(1, 24))


@FUZZ
@given(clouds())
def test_knn_is_exact_against_brute_force(case):
    points, k = case
    sqd, idx = splatkit.knn(points, k)
    n = points.shape[0]
    assert sqd.shape == (n, k) and idx.shape == (n, k)
    kk = min(k, n)
    assert (idx[:, kk:] == -1).all() and torch.isinf(sqd[:, kk:]).all()
    d = torch.cdist(points.double(), points.double()).square()
    # the returned neighbours are at the distances reported, ascending, and no point is nearer
    got = d.gather(1, idx[:, :kk])
    span = float((points.double().amax(0) - points.double().amin(0)).square().sum()) + 1e-30
    tol = 1e-5 * span  # float32 distances of the cloud's extent
    assert (got - sqd[:, :kk].double()).abs().max() <= tol
    assert (sqd[:, 1:kk] >= sqd[:, : kk - 1]).all()
    kth = torch.sort(d, dim=1).values[:, kk - 1]
    assert (got[:, -1] - kth).abs().max() <= tol
    assert all(len(set(r)) == kk for r in idx[:, :kk].tolist())  # no neighbour twice


@FUZZ
@given(clouds(), st.sampled_from([0.05, 0.3, 1.0]))
def test_voxel_downsample_matches_a_numpy_grid(case, rel_voxel):
    points, _ = case
    pd = points.double()
    extent = float((pd.amax(0) - pd.amin(0)).max())
    voxel = rel_voxel * (extent if extent > 0 else 1.0)
    vox, _, inverse = splatkit.voxel_downsample(points, voxel)
    keys = np.floor(pd.numpy() / voxel).astype(np.int64)
    uniq, inv = np.unique(keys, axis=0, return_inverse=True)
    assert vox.shape[0] == uniq.shape[0]
    # the same partition of the points (voxel ids may be numbered differently)
    pairs = set(zip(inverse.tolist(), inv.reshape(-1).tolist()))
    assert len(pairs) == uniq.shape[0]
    means = np.stack([pd.numpy()[inv.reshape(-1) == j].mean(0) for j in range(uniq.shape[0])])
    order = [j for _, j in sorted(pairs)]
    np.testing.assert_allclose(vox.double().numpy(), means[order], rtol=1e-5, atol=1e-6 * (abs(pd).max().item() + 1))
