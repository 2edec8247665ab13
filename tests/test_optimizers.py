"""``splatkit.optimizers``: gsplat 1.5.3's selective Adam step against a float64 reference, its
``SelectiveAdam`` against gsplat's own class, and a densifying training loop on it."""

from __future__ import annotations

import pytest
import torch

from conftest import devices
from splatkit import DefaultStrategy, SelectiveAdam, rasterization
from splatkit.optimizers import adam
from test_strategy import H, W
from test_strategy import _scene as strategy_scene

LR, B1, B2, EPS = 1e-2, 0.9, 0.999, 1e-8


def _adam_reference(p, g, m, v, valid, lr, b1, b2, eps):
    """float64 Adam without bias correction on the valid rows (gsplat's AdamCUDA.cu)."""
    p, g, m, v = (x.double().clone() for x in (p, g, m, v))
    m2 = b1 * m + (1 - b1) * g
    v2 = b2 * v + (1 - b2) * g * g
    p2 = p - lr * m2 / (v2.sqrt() + eps)
    rows = valid.reshape(-1, *([1] * (p.dim() - 1))).expand_as(p) if valid is not None else torch.ones_like(p, dtype=bool)
    return torch.where(rows, p2, p), torch.where(rows, m2, m), torch.where(rows, v2, v)


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("shape", [(50,), (50, 3), (50, 16, 3)])
@pytest.mark.parametrize("masked", [True, False])
def test_adam_step_matches_the_formula(device, shape, masked):
    g = torch.Generator().manual_seed(0)
    p, grad = torch.randn(shape, generator=g), torch.randn(shape, generator=g)
    m, v = torch.randn(shape, generator=g) * 0.1, torch.rand(shape, generator=g) * 0.1
    valid = torch.rand(shape[0], generator=g) < 0.6 if masked else None
    want = _adam_reference(p, grad, m, v, valid, LR, B1, B2, EPS)
    p0, m0, v0 = p.clone(), m.clone(), v.clone()
    p, grad, m, v = (x.to(device) for x in (p, grad, m, v))
    adam(p, grad, m, v, None if valid is None else valid.to(device), LR, B1, B2, EPS)
    for got, ref in zip((p, m, v), want):
        torch.testing.assert_close(got.cpu().double(), ref, rtol=1e-6, atol=1e-6)  # float32 of O(1) values
    if masked:  # hidden rows keep their bits: value and both moments
        hidden = ~valid
        for got, before in zip((p, m, v), (p0, m0, v0)):
            assert torch.equal(got.cpu()[hidden], before[hidden])
        assert not torch.equal(p.cpu()[valid], p0[valid])


def test_selective_adam_matches_gsplats_class(monkeypatch):
    """gsplat's own SelectiveAdam (pure Python over its CUDA ``adam``), with splatkit's ``adam``
    standing in for the CUDA call, and splatkit's class give the same bits over ten steps."""
    import gsplat.optimizers.selective_adam as gsa

    monkeypatch.setattr(gsa, "adam", adam)
    g = torch.Generator().manual_seed(1)
    init = {"means": torch.randn(40, 3, generator=g), "sh": torch.randn(40, 4, 3, generator=g),
            "opacities": torch.randn(40, generator=g)}
    runs = []
    for cls in (gsa.SelectiveAdam, SelectiveAdam):
        params = {k: torch.nn.Parameter(v.clone()) for k, v in init.items()}
        opts = {k: cls([{"params": [p], "lr": 1e-2 * (i + 1), "name": k}], eps=1e-15, betas=(0.9, 0.999))
                for i, (k, p) in enumerate(params.items())}
        gg = torch.Generator().manual_seed(2)
        for _ in range(10):
            vis = torch.rand(40, generator=gg) < 0.5
            for k, p in params.items():
                p.grad = torch.randn(p.shape, generator=gg)
            for o in opts.values():
                o.step(vis)
        runs.append((params, opts))
    (pa, oa), (pb, ob) = runs
    for k in init:
        assert torch.equal(pa[k], pb[k]), k
        sa, sb = oa[k].state[pa[k]], ob[k].state[pb[k]]
        assert sa.keys() == sb.keys() == {"step", "exp_avg", "exp_avg_sq"}
        assert torch.equal(sa["exp_avg"], sb["exp_avg"]) and torch.equal(sa["exp_avg_sq"], sb["exp_avg_sq"])
        assert float(sb["step"]) == 0.0  # as gsplat's: no bias correction, no step count


def test_selective_adam_in_a_densifying_loop():
    """gsplat's trainer with ``visible_adam``: DefaultStrategy grows and prunes the Gaussians and
    edits SelectiveAdam's state as Adam's; a Gaussian not visible in a step keeps its values."""
    params, _, views, Ks, target = strategy_scene("cpu", n=150, seed=3)  # (its Adam optimizers replaced)
    params["means"].data[:10, 0] += 40.0  # far outside both views
    lrs = {"means": 1e-3, "scales": 5e-3, "quats": 1e-3, "opacities": 5e-2, "sh0": 2.5e-3}
    opts = {k: SelectiveAdam([{"params": params[k], "lr": lr, "name": k}], eps=1e-15, betas=(0.9, 0.999))
            for k, lr in lrs.items()}
    strategy = DefaultStrategy(refine_start_iter=3, refine_every=4, reset_every=1000, grow_grad2d=1e-7,
                               prune_opa=0.02, verbose=False)
    strategy.check_sanity(params, opts)
    state = strategy.initialize_state(scene_scale=1.0)
    g = torch.Generator().manual_seed(4)
    far = params["means"][:10].detach().clone()
    counts, checked = [], 0
    for step in range(12):
        img, _, info = rasterization(params["means"], params["quats"], torch.exp(params["scales"]),
                                     torch.sigmoid(params["opacities"]), params["sh0"], views, Ks, W, H,
                                     sh_degree=0, packed=False)
        strategy.step_pre_backward(params, opts, state, step, info)
        torch.nn.functional.l1_loss(img, target).backward()
        visible = (info["radii"] > 0).all(-1).any(0)
        assert not visible[:10].any()
        visible &= torch.rand(visible.shape, generator=g) < 0.7  # some seen Gaussians skip a step too
        before = {k: params[k].detach().clone() for k in opts}
        moving = opts["means"].state[params["means"]]["exp_avg"].abs().sum(-1) > 0 if step else None
        for o in opts.values():
            o.step(visible)
            o.zero_grad(set_to_none=True)
        for k in opts:  # a hidden row keeps its value, though its momentum would move it under Adam
            assert torch.equal(params[k][~visible], before[k][~visible]), k
        if moving is not None:
            checked += int((moving & ~visible).sum())
        strategy.step_post_backward(params, opts, state, step, info, packed=False)
        counts.append(params["means"].shape[0])
        for k, o in opts.items():
            st = o.state[params[k]]
            assert st["exp_avg"].shape == params[k].shape and st["exp_avg_sq"].shape == params[k].shape
    assert max(counts) > 150  # it grew
    assert checked > 100  # hidden rows with momentum (a refinement that splits a row zeroes its moments)
    assert torch.equal(params["means"][:10], far)  # never seen (kept in front: new Gaussians are appended)


def test_optimizer_errors_name_the_argument():
    p = torch.zeros(5, 3)
    with pytest.raises(ValueError, match="param_grad"):
        adam(p, torch.zeros(5, 2), torch.zeros(5, 3), torch.zeros(5, 3), None, LR, B1, B2, EPS)
    with pytest.raises(ValueError, match="exp_avg"):
        adam(p, torch.zeros(5, 3), torch.zeros(5, 3, dtype=torch.float64), torch.zeros(5, 3), None, LR, B1, B2, EPS)
    with pytest.raises(ValueError, match="valid"):
        adam(p, torch.zeros(5, 3), torch.zeros(5, 3), torch.zeros(5, 3), torch.ones(5), LR, B1, B2, EPS)
    with pytest.raises(ValueError, match="valid"):
        adam(p, torch.zeros(5, 3), torch.zeros(5, 3), torch.zeros(5, 3), torch.ones(4, dtype=bool), LR, B1, B2, EPS)
    with pytest.raises(ValueError, match="contiguous"):
        adam(torch.zeros(3, 5).t(), torch.zeros(5, 3), torch.zeros(5, 3), torch.zeros(5, 3), None, LR, B1, B2, EPS)
    with pytest.raises(ValueError, match="lr"):
        adam(p, torch.zeros(5, 3), torch.zeros(5, 3), torch.zeros(5, 3), None, float("nan"), B1, B2, EPS)
    q = torch.nn.Parameter(torch.zeros(5, 3))
    q.grad = torch.ones(5, 3)
    opt = SelectiveAdam([q], eps=1e-15, betas=(0.9, 0.999))
    with pytest.raises(ValueError, match="visibility"):
        opt.step(torch.ones(4, dtype=bool))
    with pytest.raises(ValueError, match="visibility"):
        opt.step(None)
    with pytest.raises(ValueError, match="visibility"):
        opt.step(torch.ones(5))  # not bool
    # every group is checked before any steps: a mismatch in the second leaves the first as it was
    a, b = torch.nn.Parameter(torch.zeros(5, 3)), torch.nn.Parameter(torch.zeros(4, 3))
    a.grad, b.grad = torch.ones(5, 3), torch.ones(4, 3)
    both = SelectiveAdam([{"params": [a], "name": "a"}, {"params": [b], "name": "b"}], eps=1e-15, betas=(0.9, 0.999))
    with pytest.raises(ValueError, match="'b'"):
        both.step(torch.ones(5, dtype=bool))
    assert torch.equal(a, torch.zeros(5, 3)) and not both.state
    two = SelectiveAdam([{"params": [torch.nn.Parameter(torch.zeros(2)), torch.nn.Parameter(torch.zeros(2))]}],
                        eps=1e-15, betas=(0.9, 0.999))
    for t in two.param_groups[0]["params"]:
        t.grad = torch.ones(2)
    with pytest.raises(ValueError, match="one tensor"):
        two.step(torch.ones(2, dtype=bool))
