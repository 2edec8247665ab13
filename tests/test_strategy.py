"""``splatkit.strategy`` (gsplat 1.5.3's densification strategies): the ops on hand-built cases,
the MCMC kernels against float64 references, and gsplat-style training loops on
``splatkit.rasterization``."""

from __future__ import annotations

import math

import pytest
import torch

from conftest import devices
from reference import covar_preci, rotmat
from splatkit import rasterization
from splatkit.strategy import DefaultStrategy, MCMCStrategy, Strategy, StrategyError, ops

EPS32 = torch.finfo(torch.float32).eps


# ---------------------------------------------------------------------------------------------
# helpers


def _gaussians(n: int, device: str, seed: int = 0, extra: bool = False):
    """A ParameterDict of n Gaussians and one Adam per trainable parameter, each stepped once on
    random gradients so that exp_avg / exp_avg_sq are non-zero."""
    g = torch.Generator().manual_seed(seed)
    p = {
        "means": torch.randn(n, 3, generator=g),
        "scales": torch.log(torch.rand(n, 3, generator=g) * 0.05 + 0.01),
        "quats": torch.randn(n, 4, generator=g),
        "opacities": torch.randn(n, generator=g),
        "colors": torch.rand(n, 3, generator=g),
    }
    if extra:
        p["frozen"] = torch.rand(n, 2, generator=g)
    params = torch.nn.ParameterDict({k: torch.nn.Parameter(v.to(device)) for k, v in p.items()})
    if extra:
        params["frozen"].requires_grad_(False)
    optimizers = {k: torch.optim.Adam([{"params": v, "lr": 1e-3, "name": k}], eps=1e-15)
                  for k, v in params.items() if v.requires_grad}
    for k, opt in optimizers.items():
        params[k].grad = torch.randn(params[k].shape, generator=g).to(device)
        opt.step()
        opt.zero_grad(set_to_none=True)
    return params, optimizers


def _snapshot(params, optimizers):
    """Detached copies of the params and of each optimizer's state tensors."""
    ps = {k: v.detach().clone() for k, v in params.items()}
    st = {k: {kk: vv.clone() for kk, vv in opt.state[params[k]].items()} for k, opt in optimizers.items()}
    return ps, st


def _assert_consistent(params, optimizers, requires_grad=None):
    """One row per Gaussian in every param and optimizer state tensor; each optimizer holds
    exactly the current parameter object."""
    n = params["means"].shape[0]
    for k, v in params.items():
        assert v.shape[0] == n, k
        assert isinstance(v, torch.nn.Parameter)
        if requires_grad is not None:
            assert v.requires_grad == requires_grad[k]
    for k, opt in optimizers.items():
        assert len(opt.param_groups) == 1 and opt.param_groups[0]["params"][0] is params[k]
        assert list(opt.state.keys()) == [params[k]]
        for kk, vv in opt.state[params[k]].items():
            if kk != "step":
                assert vv.shape == params[k].shape, (k, kk)


def _moments(st):
    return [kk for kk in st if kk != "step"]


# ---------------------------------------------------------------------------------------------
# ops on hand-built cases


@pytest.mark.parametrize("device", devices)
def test_duplicate(device):
    params, optimizers = _gaussians(5, device, extra=True)
    p0, s0 = _snapshot(params, optimizers)
    state = {"grad2d": torch.arange(5.0, device=device), "scene_scale": 2.0}
    mask = torch.tensor([False, True, False, True, False], device=device)
    ops.duplicate(params, optimizers, state, mask)
    rows = [0, 1, 2, 3, 4, 1, 3]
    for k, v in params.items():
        assert torch.equal(v.detach(), p0[k][rows]), k
    for k, opt in optimizers.items():
        st = opt.state[params[k]]
        assert torch.equal(st["step"], s0[k]["step"])
        for kk in _moments(st):
            assert torch.equal(st[kk][:5], s0[k][kk])
            assert torch.equal(st[kk][5:], torch.zeros_like(st[kk][5:]))
    assert torch.equal(state["grad2d"], torch.tensor([0, 1, 2, 3, 4, 1, 3.0], device=device))
    assert state["scene_scale"] == 2.0
    _assert_consistent(params, optimizers, {k: k != "frozen" for k in params})


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("revised", [False, True])
def test_split(device, revised):
    params, optimizers = _gaussians(5, device)
    p0, s0 = _snapshot(params, optimizers)
    state = {"count": torch.tensor([1.0, 2, 3, 4, 5], device=device)}
    mask = torch.tensor([True, False, False, True, False], device=device)
    torch.manual_seed(7)
    ops.split(params, optimizers, state, mask, revised_opacity=revised)
    torch.manual_seed(7)
    z = torch.randn(2, 2, 3, device=device).double()  # the op's draw: [halves, split Gaussians, xyz]
    sel, rest = [0, 3], [1, 2, 4]
    order = rest + sel + sel  # unsplit, first halves, second halves
    R = rotmat(p0["quats"][sel].double())
    s = torch.exp(p0["scales"][sel].double())
    means = p0["means"][sel].double() + torch.einsum("nij,nj,bnj->bni", R, s, z)  # [2, 2, 3]
    torch.testing.assert_close(params["means"][:3].detach(), p0["means"][rest], rtol=0, atol=0)
    torch.testing.assert_close(params["means"][3:].detach().double(), means.reshape(4, 3), rtol=1e-6, atol=1e-6)
    log_s = torch.log(s / 1.6)
    torch.testing.assert_close(params["scales"][3:].detach().double(), torch.cat([log_s, log_s]), rtol=1e-6, atol=1e-6)
    o = p0["opacities"].double()
    if revised:
        o_half = torch.logit(1 - torch.sqrt(1 - torch.sigmoid(o[sel])))
        torch.testing.assert_close(params["opacities"][3:].detach().double(), torch.cat([o_half, o_half]),
                                   rtol=1e-5, atol=1e-5)
    else:
        assert torch.equal(params["opacities"].detach(), p0["opacities"][order])
    for k in ("quats", "colors"):
        assert torch.equal(params[k].detach(), p0[k][order])
    for k, opt in optimizers.items():
        st = opt.state[params[k]]
        for kk in _moments(st):
            assert torch.equal(st[kk][:3], s0[k][kk][rest])
            assert torch.equal(st[kk][3:], torch.zeros_like(st[kk][3:]))
    assert torch.equal(state["count"], torch.tensor([2.0, 3, 5, 1, 4, 1, 4], device=device))
    _assert_consistent(params, optimizers)


@pytest.mark.parametrize("device", devices)
def test_remove_and_reset_opa(device):
    params, optimizers = _gaussians(6, device)
    with torch.no_grad():
        params["opacities"].copy_(torch.tensor([-6.0, -4.0, 0.0, 2.0, -5.0, 3.0]))
    p0, s0 = _snapshot(params, optimizers)
    state = {"grad2d": torch.arange(6.0, device=device)}
    ops.remove(params, optimizers, state, torch.tensor([0, 1, 0, 0, 1, 0], dtype=torch.bool, device=device))
    keep = [0, 2, 3, 5]
    for k in params:
        assert torch.equal(params[k].detach(), p0[k][keep])
    for k, opt in optimizers.items():
        for kk in _moments(opt.state[params[k]]):
            assert torch.equal(opt.state[params[k]][kk], s0[k][kk][keep])
    assert torch.equal(state["grad2d"], torch.tensor([0.0, 2, 3, 5], device=device))

    means = params["means"]
    ops.reset_opa(params, optimizers, state, value=0.01)
    limit = math.log(0.01 / 0.99)  # logit(0.01) = -4.59512
    torch.testing.assert_close(params["opacities"].detach().cpu(), torch.tensor([-6.0, limit, limit, limit]))
    st = optimizers["opacities"].state[params["opacities"]]
    assert int(st["step"]) == 1
    for kk in _moments(st):
        assert torch.equal(st[kk], torch.zeros(4, device=device))
    assert params["means"] is means  # only the opacities are replaced
    _assert_consistent(params, optimizers)


# ---------------------------------------------------------------------------------------------
# DefaultStrategy on a constructed case
#
# Two cameras, 20 x 10 pixels: a means2d gradient (gx, gy) counts as (10 * 2 gx, 5 * 2 gy) in
# [-1, 1] screen units summed over cameras. Per Gaussian (grow_grad2d = 0.5, grow_scale3d = 0.01):
#   0: small, normalised |grad| 1.0 in camera 0, not seen by camera 1 -> mean 1.0: duplicated
#   1: small, 0.4 in both cameras -> mean 0.4 (the sum 0.8 would grow it): kept
#   2: large, (0.6, 0.8) in camera 0, not seen by camera 1 -> 1.0: split
#   3: large, 0.3 and 0.9 -> mean 0.6: split
#   4: opacity sigmoid(-4) = 0.018 < prune_opa 0.05, 0.1 in camera 1: pruned
#   5: radii (3, 0) and (0, 0): never visible, its gradient is ignored: kept


def _default_case(device, packed=False):
    n, C, W, H = 6, 2, 20, 10
    params, optimizers = _gaussians(n, device, seed=3)
    with torch.no_grad():
        small, large = math.log(0.005), math.log(0.05)
        params["scales"].copy_(torch.tensor([[small] * 3, [small] * 3, [small, large, small], [large] * 3,
                                             [small] * 3, [small] * 3]))
        params["opacities"].copy_(torch.tensor([1.0, 1.0, 1.0, 1.0, -4.0, 1.0]))
    norm = torch.zeros(C, n, 2)  # gradients in normalised units, converted to pixels below
    norm[0, 0] = torch.tensor([1.0, 0.0])
    norm[:, 1] = torch.tensor([0.0, 0.4])
    norm[0, 2] = torch.tensor([0.6, 0.8])
    norm[0, 3], norm[1, 3] = torch.tensor([0.3, 0.0]), torch.tensor([0.0, -0.9])
    norm[1, 4] = torch.tensor([0.1, 0.0])
    norm[:, 5] = torch.tensor([5.0, 5.0])
    grad = norm / torch.tensor([W / 2 * C, H / 2 * C])
    radii = torch.full((C, n, 2), 4, dtype=torch.int32)
    radii[1, 0] = 0
    radii[1, 2] = 0
    radii[0, 4] = 0
    radii[0, 5] = torch.tensor([3, 0])
    radii[1, 5] = 0
    radii[0, 2] = torch.tensor([7, 2])  # the 2D scale test reads the larger axis: 7 / 20
    vis = (radii > 0).all(-1)
    if packed:
        cam, gid = torch.where(vis)
        m2d, radii, gids = torch.zeros(len(gid), 2), radii[vis], gid
        grad = grad[vis]
    else:
        m2d, gids = torch.zeros(C, n, 2), None
    means2d = m2d.to(device).requires_grad_()
    means2d.grad = grad.to(device)
    info = {"width": W, "height": H, "n_cameras": C, "radii": radii.to(device), "means2d": means2d,
            "gaussian_ids": None if gids is None else gids.to(device)}
    return params, optimizers, info


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("packed", [False, True])
def test_default_strategy_grow_and_prune(device, packed):
    params, optimizers, info = _default_case(device, packed)
    p0, s0 = _snapshot(params, optimizers)
    strategy = DefaultStrategy(prune_opa=0.05, grow_grad2d=0.5, refine_start_iter=1, refine_every=2,
                               reset_every=100)
    strategy.check_sanity(params, optimizers)
    state = strategy.initialize_state()
    assert set(state) == {"grad2d", "count", "scene_scale"}
    strategy.step_pre_backward(params, optimizers, state, 1, info)
    strategy.step_post_backward(params, optimizers, state, 1, info, packed=packed)  # accumulate only
    torch.testing.assert_close(state["grad2d"].cpu(), torch.tensor([1.0, 0.8, 1.0, 1.2, 0.1, 0.0]))
    assert torch.equal(state["count"].cpu(), torch.tensor([1.0, 2, 1, 2, 1, 0]))
    assert params["means"].shape[0] == 6

    torch.manual_seed(11)
    strategy.step_post_backward(params, optimizers, state, 2, info, packed=packed)  # refine
    torch.manual_seed(11)
    z = torch.randn(2, 2, 3, device=device).double()
    # duplicate 0 -> [0..5, 0']; split 2, 3 -> [0, 1, 4, 5, 0', 2a, 3a, 2b, 3b]; prune 4
    order = [0, 1, 5, 0, 2, 3, 2, 3]
    assert params["means"].shape[0] == 8
    for k in ("quats", "opacities", "colors"):
        assert torch.equal(params[k].detach(), p0[k][order])
    assert torch.equal(params["means"][:4].detach(), p0["means"][[0, 1, 5, 0]])
    R, s = rotmat(p0["quats"][[2, 3]].double()), torch.exp(p0["scales"][[2, 3]].double())
    halves = p0["means"][[2, 3]].double() + torch.einsum("nij,nj,bnj->bni", R, s, z)
    torch.testing.assert_close(params["means"][4:].detach().double(), halves.reshape(4, 3), rtol=1e-6, atol=1e-6)
    for k, opt in optimizers.items():
        st = opt.state[params[k]]
        for kk in _moments(st):
            assert torch.equal(st[kk][:3], s0[k][kk][[0, 1, 5]])
            assert torch.equal(st[kk][3:], torch.zeros_like(st[kk][3:]))
    assert torch.equal(state["grad2d"], torch.zeros(8, device=device))
    assert torch.equal(state["count"], torch.zeros(8, device=device))
    _assert_consistent(params, optimizers)


@pytest.mark.parametrize("device", devices)
def test_default_strategy_absgrad_and_scale2d(device):
    params, optimizers, info = _default_case(device)
    # absgrad: only Gaussian 1 is high (1.2 normalised in camera 0, seen by both: mean 0.6); it
    # is small: duplicated
    absg = torch.zeros(2, 6, 2)
    absg[0, 1, 0] = 1.2 / 20
    info["means2d"].absgrad = absg.to(device)
    strategy = DefaultStrategy(prune_opa=0.001, grow_grad2d=0.5, refine_start_iter=0, refine_every=1,
                               absgrad=True, reset_every=100)
    state = strategy.initialize_state()
    strategy.step_post_backward(params, optimizers, state, 1, info)
    assert params["means"].shape[0] == 7
    assert torch.equal(params["colors"][6], params["colors"][1])

    # 2D scale: radii / max(W, H) = 7 / 20 for Gaussian 2 (its largest over axes and cameras),
    # 4 / 20 for the other visible ones; grow_scale2d 0.3 splits 2 with no gradient test passing
    params, optimizers, info = _default_case(device)
    strategy = DefaultStrategy(prune_opa=0.001, grow_grad2d=10.0, grow_scale2d=0.3, refine_scale2d_stop_iter=5,
                               refine_start_iter=2, refine_every=1, reset_every=100)
    state = strategy.initialize_state()
    assert state["radii"] is None
    strategy.step_post_backward(params, optimizers, state, 1, info)
    torch.testing.assert_close(state["radii"].cpu(), torch.tensor([4, 4, 7, 4, 4, 0]) / 20.0)
    p0, _ = _snapshot(params, optimizers)
    strategy.step_post_backward(params, optimizers, state, 3, info)
    assert params["means"].shape[0] == 7 and state["radii"].shape == (7,)
    assert torch.equal(params["colors"].detach(), p0["colors"][[0, 1, 3, 4, 5, 2, 2]])
    with pytest.raises(StrategyError, match="absgrad"):
        params, optimizers, info = _default_case(device)
        DefaultStrategy(absgrad=True).step_post_backward(params, optimizers, DefaultStrategy().initialize_state(),
                                                         1, info)


@pytest.mark.parametrize("device", devices)
def test_default_strategy_schedule(device):
    """Opacity reset every reset_every steps (not at 0), refinement paused after a reset,
    large Gaussians pruned only past reset_every, nothing after refine_stop_iter."""
    params, optimizers, info = _default_case(device)
    colors = params["colors"].detach().clone()
    strategy = DefaultStrategy(prune_opa=0.005, grow_grad2d=1e9, refine_start_iter=0, refine_every=2,
                               reset_every=4, pause_refine_after_reset=2, prune_scale3d=0.04,
                               refine_stop_iter=9)
    state = strategy.initialize_state()
    limit = math.log(0.01 / 0.99)
    grown = []
    for step in range(0, 11):
        before = params["opacities"].detach().clone()
        n_before = params["means"].shape[0]
        st_before = optimizers["opacities"].state[params["opacities"]]["exp_avg"].clone()
        m2d = torch.zeros(2, n_before, 2, device=device, requires_grad=True)
        m2d.grad = torch.zeros_like(m2d)
        info.update(means2d=m2d, radii=torch.full((2, n_before, 2), 4, dtype=torch.int32, device=device))
        strategy.step_post_backward(params, optimizers, state, step, info)
        if params["means"].shape[0] != n_before:
            grown.append(step)
        if step in (4, 8):  # reset
            assert torch.equal(params["opacities"].detach(), torch.clamp(before, max=torch.logit(torch.tensor(0.01))
                                                                         .item()))
            assert params["opacities"].detach().max().item() == pytest.approx(limit, abs=1e-6)
            assert torch.equal(optimizers["opacities"].state[params["opacities"]]["exp_avg"],
                               torch.zeros_like(before))
        elif n_before == params["means"].shape[0]:
            assert torch.equal(params["opacities"].detach(), before), step
            assert torch.equal(optimizers["opacities"].state[params["opacities"]]["exp_avg"], st_before)
    # refine steps: 2 (2 % 4 = 2 >= pause), 4 and 8 paused (% 4 = 0 < 2), 6 (6 % 4 = 2): only at 6
    # are the two large Gaussians (2 and 3, largest scale 0.05 > 0.04) pruned: step > reset_every
    assert grown == [6]
    assert torch.equal(params["colors"].detach(), colors[[0, 1, 4, 5]])
    _assert_consistent(params, optimizers)


def test_check_sanity_errors():
    params, optimizers = _gaussians(4, "cpu")
    for s in (DefaultStrategy(), MCMCStrategy()):
        s.check_sanity(params, optimizers)
        with pytest.raises(StrategyError, match="same keys"):
            s.check_sanity(params, {k: v for k, v in optimizers.items() if k != "colors"})
        two = dict(optimizers, colors=torch.optim.Adam([params["colors"]]))
        two["colors"].add_param_group({"params": [torch.nn.Parameter(torch.zeros(1))]})
        with pytest.raises(AssertionError, match="one param_group"):
            s.check_sanity(params, two)
        p = torch.nn.ParameterDict({k: v for k, v in params.items() if k != "quats"})
        with pytest.raises(ValueError, match="quats"):
            s.check_sanity(p, {k: v for k, v in optimizers.items() if k != "quats"})
    assert isinstance(DefaultStrategy(), Strategy)
    params, optimizers, info = _default_case("cpu")
    del info["n_cameras"]
    with pytest.raises(StrategyError, match="n_cameras"):
        DefaultStrategy().step_post_backward(params, optimizers, DefaultStrategy().initialize_state(), 0, info)
    params, optimizers, info = _default_case("cpu")
    info["means2d"].grad = None
    with pytest.raises(StrategyError, match="step_pre_backward"):
        DefaultStrategy().step_post_backward(params, optimizers, DefaultStrategy().initialize_state(), 0, info)


@pytest.mark.parametrize("with_ut", [True, False])
def test_default_strategy_names_the_eval3d_limit(with_ut):
    """A 3D-evaluated render composites from the 3D Gaussians, so its means2d gets no gradient (as in
    gsplat 1.5.3; with the UT projection means2d does not even require one): DefaultStrategy says so
    and points to MCMCStrategy, which trains such a scene."""
    torch.manual_seed(0)
    params, optimizers, views, Ks, target = _scene("cpu")

    def render():
        return rasterization(
            means=params["means"], quats=params["quats"], scales=torch.exp(params["scales"]),
            opacities=torch.sigmoid(params["opacities"]), colors=params["sh0"], viewmats=views, Ks=Ks,
            width=W, height=H, sh_degree=0, packed=False, with_ut=with_ut, with_eval3d=True)

    default = DefaultStrategy(refine_start_iter=0, refine_every=1)
    renders, _, info = render()
    if with_ut:
        with pytest.raises(StrategyError, match="with_ut=True or with_eval3d=True.*MCMCStrategy"):
            default.step_pre_backward(params, optimizers, default.initialize_state(), 0, info)
    else:
        default.step_pre_backward(params, optimizers, default.initialize_state(), 0, info)
        torch.nn.functional.l1_loss(renders, target).backward()
        assert info["means2d"].grad is None and params["means"].grad.abs().sum() > 0
        with pytest.raises(StrategyError, match="with_eval3d=True.*MCMCStrategy"):
            default.step_post_backward(params, optimizers, default.initialize_state(), 0, info)
    for opt in optimizers.values():
        opt.zero_grad(set_to_none=True)

    mcmc = MCMCStrategy(refine_start_iter=0, refine_every=1)
    state, n = mcmc.initialize_state(), params["means"].shape[0]
    renders, _, info = render()
    mcmc.step_pre_backward(params, optimizers, state, 1, info)
    torch.nn.functional.l1_loss(renders, target).backward()
    mcmc.step_post_backward(params, optimizers, state, 1, info, lr=1e-3)
    assert params["means"].shape[0] > n  # relocated and grew


# ---------------------------------------------------------------------------------------------
# MCMC: relocation kernel, relocate / sample_add, noise


def _relocation_reference(o, s, ratios, n_max=51):
    """gsplat's double sum (eq. 9) in float64 with exact binomials."""
    o, s = o.double().cpu(), s.double().cpu()
    n = ratios.cpu().clamp(1, n_max).long()
    x = 1 - (1 - o) ** (1.0 / n)
    denom = torch.zeros_like(o)
    for m in n.unique().tolist():
        rows = n == m
        xs = x[rows]
        for i in range(1, m + 1):
            for k in range(i):
                denom[rows] += math.comb(i - 1, k) * (-1) ** k / math.sqrt(k + 1) * xs ** (k + 1)
    coeff = torch.where(denom != 0, o / denom, torch.ones_like(o))
    return x, s * coeff[:, None]


@pytest.mark.parametrize("device", devices)
def test_compute_relocation(device):
    g = torch.Generator().manual_seed(5)
    n = 400
    o = torch.rand(n, generator=g)
    o[:8] = torch.tensor([1 - EPS32, 1 - 0.5 * EPS32, 1e-7, 0.0, 1e-3, 0.999, 0.5, 0.005])
    s = torch.rand(n, 3, generator=g) + 0.01
    ratios = torch.randint(-3, 60, (n,), generator=g)  # clamped to [1, 51]
    ratios[:8] = 51
    ratios[8:12] = torch.tensor([0, 1, 52, 100])
    binoms = MCMCStrategy().initialize_state()["binoms"]
    r_in = ratios.clone()
    new_o, new_s = ops.compute_relocation(o.to(device), s.to(device), ratios.to(device), binoms.to(device))
    assert torch.equal(ratios, r_in)  # not clamped in place
    x, ref_s = _relocation_reference(o, s, ratios)
    torch.testing.assert_close(new_o.cpu().double(), x, rtol=2e-7, atol=1e-12)
    torch.testing.assert_close(new_s.cpu().double(), ref_s, rtol=2e-6, atol=0)
    # hand cases: one copy is the Gaussian itself; two copies: o' = 1 - sqrt(1 - o), D = 2o' - o'^2/sqrt(2)
    one = ops.compute_relocation(o[20:30].to(device), s[20:30].to(device), torch.ones(10, dtype=torch.int64,
                                                                                        device=device), binoms.to(device))
    torch.testing.assert_close(one[0].cpu(), o[20:30], rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(one[1].cpu(), s[20:30], rtol=1e-6, atol=0)
    two = ops.compute_relocation(torch.tensor([0.75], device=device), torch.ones(1, 3, device=device),
                                 torch.tensor([2], device=device), binoms.to(device))
    assert two[0].item() == pytest.approx(0.5, rel=1e-7)
    assert two[1][0, 0].item() == pytest.approx(0.75 / (1.0 - 0.25 / math.sqrt(2)), rel=1e-6)
    # o = 0: the limit o / D -> 1 keeps the scale, no 0 / 0
    assert torch.equal(new_s[3].cpu(), s[3])
    with pytest.raises(ValueError, match="ratios"):
        ops.compute_relocation(o, s, ratios.float(), binoms)


def _mcmc_case(device, n=10, column=False):
    """Ten Gaussians, four of them dead (opacity <= 0.005); ``column``: opacities [N, 1] (gsplat
    takes [N] or [N, 1])."""
    params, optimizers = _gaussians(n, device, seed=9, extra=True)
    with torch.no_grad():
        params["opacities"].copy_(torch.tensor([2.0, -7.0, 0.5, -8.0, 1.5, -6.0, 3.0, 0.0, -9.0, 1.0][:n]))
    if column:
        params["opacities"] = torch.nn.Parameter(params["opacities"].detach()[:, None].clone())
        optimizers["opacities"] = torch.optim.Adam([params["opacities"]], lr=1e-3)
        params["opacities"].grad = torch.ones_like(params["opacities"])
        optimizers["opacities"].step()
        optimizers["opacities"].zero_grad(set_to_none=True)
    return params, optimizers


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("column", [False, True])
def test_relocate(device, column):
    params, optimizers = _mcmc_case(device, column=column)
    p0, s0 = _snapshot(params, optimizers)
    binoms = MCMCStrategy().initialize_state()["binoms"].to(device)
    state = {"extra": torch.ones(10, device=device)}
    logits0 = p0["opacities"].flatten()
    dead = torch.sigmoid(logits0) <= 0.005  # 1, 3, 5, 8
    alive = torch.where(~dead)[0]
    torch.manual_seed(4)
    ops.relocate(params, optimizers, state, dead, binoms, min_opacity=0.005)
    torch.manual_seed(4)
    sampled = alive[torch.multinomial(torch.sigmoid(logits0)[alive], 4, replacement=True)]
    dead_idx = torch.where(dead)[0]
    ratios = torch.bincount(sampled)[sampled] + 1
    x, ref_s = _relocation_reference(torch.sigmoid(logits0[sampled]), torch.exp(p0["scales"][sampled]), ratios)
    x = x.clamp(0.005, 1 - EPS32)
    assert params["opacities"].shape == p0["opacities"].shape
    torch.testing.assert_close(torch.sigmoid(params["opacities"].flatten()[sampled].double()).cpu(), x, rtol=1e-6,
                               atol=1e-7)
    torch.testing.assert_close(torch.exp(params["scales"][sampled].double()).cpu(), ref_s, rtol=2e-6, atol=0)
    for k, v in params.items():
        assert torch.equal(v[dead_idx], v[sampled]), k  # the dead take their draw's parameters
        untouched = torch.ones(10, dtype=torch.bool, device=device)
        untouched[dead_idx] = False
        untouched[sampled] = False
        assert torch.equal(v[untouched], p0[k][untouched])
        if k not in ("opacities", "scales"):
            assert torch.equal(v[sampled], p0[k][sampled])
    for k, opt in optimizers.items():
        st = opt.state[params[k]]
        for kk in _moments(st):
            assert torch.equal(st[kk][sampled], torch.zeros_like(st[kk][sampled]))
            keep = torch.ones(10, dtype=torch.bool, device=device)
            keep[sampled] = False
            assert torch.equal(st[kk][keep], s0[k][kk][keep])  # the dead rows' moments too (as gsplat)
    assert torch.equal(state["extra"][sampled], torch.zeros(len(sampled), device=device))
    _assert_consistent(params, optimizers)


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("column", [False, True])
def test_sample_add(device, column):
    params, optimizers = _mcmc_case(device, column=column)
    p0, s0 = _snapshot(params, optimizers)
    binoms = MCMCStrategy().initialize_state()["binoms"].to(device)
    state = {"extra": torch.ones(10, device=device)}
    torch.manual_seed(8)
    ops.sample_add(params, optimizers, state, 6, binoms, min_opacity=0.005)
    torch.manual_seed(8)
    logits0 = p0["opacities"].flatten()
    sampled = torch.multinomial(torch.sigmoid(logits0), 6, replacement=True)
    ratios = torch.bincount(sampled)[sampled] + 1
    x, ref_s = _relocation_reference(torch.sigmoid(logits0[sampled]), torch.exp(p0["scales"][sampled]), ratios)
    x = x.clamp(0.005, 1 - EPS32)
    assert params["means"].shape[0] == 16 and params["opacities"].shape[1:] == p0["opacities"].shape[1:]
    torch.testing.assert_close(torch.sigmoid(params["opacities"][10:].flatten().double()).cpu(), x, rtol=1e-6,
                               atol=1e-7)
    torch.testing.assert_close(torch.exp(params["scales"][10:].double()).cpu(), ref_s, rtol=2e-6, atol=0)
    for k, v in params.items():
        assert torch.equal(v[10:], v[sampled]), k  # the originals drawn were updated in place too
        if k not in ("opacities", "scales"):
            assert torch.equal(v[:10], p0[k])
    for k, opt in optimizers.items():
        st = opt.state[params[k]]
        for kk in _moments(st):
            assert torch.equal(st[kk][:10], s0[k][kk])
            assert torch.equal(st[kk][10:], torch.zeros_like(st[kk][10:]))
    assert torch.equal(state["extra"], torch.cat([torch.ones(10), torch.zeros(6)]).to(device))
    _assert_consistent(params, optimizers)


def _noise_reference(quats, log_scales, logits, noise, scaler, bound=False):
    """Sigma (z w scaler) in float64; with ``bound`` also |Sigma| |z w scaler|, the scale of the
    float32 rounding error of the matrix-vector product (its components may cancel)."""
    cov, _ = covar_preci(quats.double(), torch.exp(log_scales.double()))
    o = torch.sigmoid(logits.double().flatten())
    w = 1 / (1 + torch.exp(-100 * ((1 - o) - 0.995)))
    v = noise.double() * w[:, None] * scaler
    out = torch.einsum("bij,bj->bi", cov, v)
    return (out, torch.einsum("bij,bj->bi", cov.abs(), v.abs())) if bound else out


@pytest.mark.parametrize("device", devices)
def test_position_noise(device):
    g = torch.Generator().manual_seed(2)
    n = 300
    quats = torch.randn(n, 4, generator=g)
    log_scales = torch.randn(n, 3, generator=g) - 2
    logits = torch.randn(n, generator=g) * 4 - 3  # opacities from ~1e-5 to ~1: weights 0 .. ~1
    logits[:3] = torch.tensor([-100.0, 100.0, math.log(0.005 / 0.995)])
    noise = torch.randn(n, 3, generator=g)
    delta = ops.position_noise(quats.to(device), log_scales.to(device), logits.to(device), noise.to(device), 0.37)
    ref, scale = _noise_reference(quats, log_scales, logits, noise, 0.37, bound=True)
    # float32: a few ulps of each product, and w's slope (100 w (1 - w)) times o's rounding
    assert ((delta.cpu().double() - ref).abs() <= 1e-5 * scale + 1e-30).all()
    assert delta[1].abs().max().item() < 1e-20  # opaque: does not move
    assert ref[:, 0].abs().max() > 1e-3  # (the transparent ones do)

    # the op: means += position_noise(..., torch.randn_like(means), lr * noise_lr); nothing else
    params, optimizers = _mcmc_case(device)
    p0, s0 = _snapshot(params, optimizers)
    torch.manual_seed(3)
    ops.inject_noise_to_position(params, optimizers, {}, scaler=0.2)
    torch.manual_seed(3)
    z = torch.randn_like(p0["means"])
    expect = p0["means"].double().cpu() + _noise_reference(p0["quats"].cpu(), p0["scales"].cpu(),
                                                           p0["opacities"].cpu(), z.cpu(), 0.2)
    torch.testing.assert_close(params["means"].detach().double().cpu(), expect, rtol=1e-6, atol=1e-7)
    for k in ("scales", "quats", "opacities", "colors", "frozen"):
        assert torch.equal(params[k], p0[k])
    assert (params["means"].detach() != p0["means"]).any()


# ---------------------------------------------------------------------------------------------
# gsplat-style training loops on splatkit.rasterization (simple_trainer.py's order of calls)

W, H, C = 32, 24, 2


def _scene(device, n=120, seed=0):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * 0.4
    params = torch.nn.ParameterDict({
        "means": torch.nn.Parameter(means),
        "scales": torch.nn.Parameter(torch.log(torch.rand(n, 3, generator=g) * 0.04 + 0.005)),
        "quats": torch.nn.Parameter(torch.rand(n, 4, generator=g)),
        "opacities": torch.nn.Parameter(torch.logit(torch.rand(n, generator=g) * 0.9 + 0.05)),
        "sh0": torch.nn.Parameter(torch.rand(n, 1, 3, generator=g) - 0.5),
        "features": torch.nn.Parameter(torch.rand(n, 2, generator=g)),  # not rendered, never gets a grad
    }).to(device)
    params["features"].requires_grad_(False)
    lrs = {"means": 1.6e-4, "scales": 5e-3, "quats": 1e-3, "opacities": 5e-2, "sh0": 2.5e-3}
    optimizers = {name: torch.optim.Adam([{"params": params[name], "lr": lr, "name": name}], eps=1e-15,
                                         betas=(0.9, 0.999)) for name, lr in lrs.items()}
    view = torch.eye(4)
    views = torch.stack([view, view.clone()])
    views[0, 2, 3], views[1, 2, 3], views[1, 0, 3] = 3.0, 3.2, 0.3
    Ks = torch.tensor([[30.0, 0, W / 2], [0, 30.0, H / 2], [0, 0, 1]]).expand(C, 3, 3)
    target = torch.rand(C, H, W, 3, generator=g)
    return params, optimizers, views.to(device), Ks.to(device), target.to(device)


def _train(strategy, device, steps, packed, seed=0, on_refine=None, after=None):
    """Runs ``steps`` steps the way gsplat's simple_trainer does; returns the params, optimizers
    and the Gaussian count after each step."""
    torch.manual_seed(seed)
    params, optimizers, views, Ks, target = _scene(device, seed=seed)
    requires_grad = {k: v.requires_grad for k, v in params.items()}
    strategy.check_sanity(params, optimizers)
    state = strategy.initialize_state(scene_scale=1.0) if isinstance(strategy, DefaultStrategy) \
        else strategy.initialize_state()
    counts = []
    for step in range(steps):
        renders, alphas, info = rasterization(
            means=params["means"], quats=params["quats"], scales=torch.exp(params["scales"]),
            opacities=torch.sigmoid(params["opacities"]), colors=params["sh0"], viewmats=views, Ks=Ks,
            width=W, height=H, sh_degree=0, packed=packed,
            absgrad=isinstance(strategy, DefaultStrategy) and strategy.absgrad)
        strategy.step_pre_backward(params=params, optimizers=optimizers, state=state, step=step, info=info)
        loss = torch.nn.functional.l1_loss(renders, target)
        loss.backward()
        for opt in optimizers.values():
            opt.step()
            opt.zero_grad(set_to_none=True)
        if on_refine is not None:
            on_refine(step, params, state)
        if isinstance(strategy, DefaultStrategy):
            strategy.step_post_backward(params=params, optimizers=optimizers, state=state, step=step, info=info,
                                        packed=packed)
        else:
            strategy.step_post_backward(params=params, optimizers=optimizers, state=state, step=step, info=info,
                                        lr=optimizers["means"].param_groups[0]["lr"])
        if after is not None:
            after(step, params, state)
        counts.append(params["means"].shape[0])
        _assert_consistent(params, optimizers, requires_grad)
        assert params["features"].grad is None
    return params, optimizers, counts


def _train_checked_default(packed, device="cpu"):
    """DefaultStrategy in the loop, with each refinement's count predicted by the test from its
    own accumulation of the meta's gradients: N + n_dupli + n_split - n_prune, where the pruned
    set is counted over the grown set (duplicates and both halves inherit opacity)."""
    strategy = DefaultStrategy(grow_grad2d=2e-3, grow_scale3d=0.02, prune_opa=0.1, refine_start_iter=1,
                               refine_every=3, reset_every=7, refine_stop_iter=11)
    torch.manual_seed(0)
    params, optimizers, views, Ks, target = _scene(device)
    requires_grad = {k: v.requires_grad for k, v in params.items()}
    strategy.check_sanity(params, optimizers)
    state = strategy.initialize_state()
    grad2d = count = None
    history = []
    for step in range(12):
        renders, alphas, info = rasterization(
            means=params["means"], quats=params["quats"], scales=torch.exp(params["scales"]),
            opacities=torch.sigmoid(params["opacities"]), colors=params["sh0"], viewmats=views, Ks=Ks,
            width=W, height=H, sh_degree=0, packed=packed)
        strategy.step_pre_backward(params, optimizers, state, step, info)
        torch.nn.functional.l1_loss(renders, target).backward()
        for opt in optimizers.values():
            opt.step()
            opt.zero_grad(set_to_none=True)
        n = params["means"].shape[0]
        # the test's own accumulation (float64): per visible (camera, Gaussian) pair
        g = info["means2d"].grad.double().cpu() * torch.tensor([W / 2 * C, H / 2 * C], dtype=torch.float64)
        if packed:
            ids, norms = info["gaussian_ids"].cpu(), g.norm(dim=-1)
        else:
            vis = (info["radii"] > 0).all(-1).cpu()
            ids, norms = torch.where(vis)[1], g[vis].norm(dim=-1)
        if grad2d is None:
            grad2d, count = torch.zeros(n, dtype=torch.float64), torch.zeros(n, dtype=torch.float64)
        grad2d = grad2d.index_add(0, ids, norms)
        count = count.index_add(0, ids, torch.ones_like(norms))
        expect = n
        if step > 1 and step % 3 == 0 and step < 11:
            mean = grad2d / count.clamp_min(1)
            assert ((mean / 2e-3 - 1).abs() > 1e-4).all()  # no borderline case for float32 to flip
            high = mean > 2e-3
            scales, opac = params["scales"].detach().cpu(), params["opacities"].detach().cpu()
            small = torch.exp(scales).max(-1).values <= 0.02
            low = torch.sigmoid(opac) < 0.1
            dup, spl = high & small, high & ~small
            n_prune = int((low & ~spl).sum() + (low & dup).sum() + 2 * (low & spl).sum())
            if step > 7:
                big = torch.exp(scales).max(-1).values > 0.1
                n_prune += int((big & ~low & ~spl).sum() + (big & ~low & dup).sum())
                # split halves have scale / 1.6: re-test them
                half_big = torch.exp(scales).max(-1).values / 1.6 > 0.1
                n_prune += 2 * int((half_big & ~low & spl).sum())
            expect = n + int(dup.sum()) + int(spl.sum()) - n_prune
            history.append((step, int(dup.sum()), int(spl.sum()), n_prune))
        frozen = state["grad2d"].clone() if state["grad2d"] is not None else None
        strategy.step_post_backward(params, optimizers, state, step, info, packed=packed)
        if step >= 11:  # refine_stop_iter: nothing is accumulated or changed
            assert params["means"].shape[0] == n and torch.equal(state["grad2d"], frozen)
        elif step > 1 and step % 3 == 0:
            assert params["means"].shape[0] == expect, (step, history[-1])
            grad2d = torch.zeros(expect, dtype=torch.float64)
            count = torch.zeros(expect, dtype=torch.float64)
            assert torch.equal(state["grad2d"].cpu(), torch.zeros(expect))
        else:
            torch.testing.assert_close(state["grad2d"].double().cpu(), grad2d, rtol=1e-5, atol=1e-9)
            assert torch.equal(state["count"].double().cpu(), count)
        if step == 7:  # opacity reset at reset_every
            assert torch.sigmoid(params["opacities"]).max().item() <= 0.2 + 1e-6
        _assert_consistent(params, optimizers, requires_grad)
        assert params["features"].grad is None
    return history


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("packed", [False, True])
def test_default_strategy_loop_counts(device, packed):
    history = _train_checked_default(packed, device)
    assert sum(d for _, d, _, _ in history) > 0  # duplicated
    assert sum(s for _, _, s, _ in history) > 0  # split
    assert sum(p for _, _, _, p in history) > 0  # pruned


@pytest.mark.parametrize("device", devices)
def test_mcmc_strategy_training_loop(device):
    strategy = MCMCStrategy(cap_max=140, refine_start_iter=1, refine_every=2, refine_stop_iter=9, min_opacity=0.15,
                            noise_lr=5e5)
    dead_before, dead_after = [], []

    def dead(step, params):
        return int((torch.sigmoid(params["opacities"]) < 0.15 * (1 - 1e-5)).sum())

    params, optimizers, counts = _train(
        strategy, device, 11, packed=True,
        on_refine=lambda step, params, state: dead_before.append(dead(step, params)) if step in (2, 4, 6, 8) else None,
        after=lambda step, params, state: dead_after.append(dead(step, params)) if step in (2, 4, 6, 8) else None)
    # +5% per refinement (steps 2, 4, 6, 8), capped: 120 -> 126 -> 132 -> 138 -> 140
    assert counts == [120, 120, 126, 126, 132, 132, 138, 138, 140, 140, 140]
    assert dead_before[0] > 0 and dead_after == [0, 0, 0, 0]  # every dead Gaussian was relocated


def test_training_loops_deterministic():
    """Two seeded CPU runs are bitwise equal (growth draws, splits, relocation, noise)."""
    for make, packed in ((lambda: DefaultStrategy(grow_grad2d=2e-3, grow_scale3d=0.02, prune_opa=0.1,
                                                  refine_start_iter=1, refine_every=3, reset_every=7), False),
                         (lambda: MCMCStrategy(cap_max=200, refine_start_iter=1, refine_every=2,
                                               min_opacity=0.05), True)):
        a, _, ca = _train(make(), "cpu", 7, packed, seed=1)
        b, _, cb = _train(make(), "cpu", 7, packed, seed=1)
        assert ca == cb
        for k in a:
            assert torch.equal(a[k], b[k]), k


@pytest.mark.parametrize("device", devices)
def test_meta_has_what_the_strategies_read(device):
    """splatkit.rasterization's meta as gsplat 1.5.3's: the keys, shapes and dtypes read by the
    strategies, a means2d that keeps its gradient, and .absgrad with absgrad=True."""
    params, optimizers, views, Ks, target = _scene(device, n=40)
    n = 40
    for packed in (False, True):
        renders, _, info = rasterization(params["means"], params["quats"], torch.exp(params["scales"]),
                                         torch.sigmoid(params["opacities"]), params["sh0"], views, Ks, W, H,
                                         sh_degree=0, packed=packed, absgrad=True)
        for key in ("width", "height", "n_cameras", "radii", "gaussian_ids", "means2d"):
            assert key in info
        assert (info["width"], info["height"], info["n_cameras"]) == (W, H, C)
        assert info["radii"].dtype == torch.int32
        DefaultStrategy().step_pre_backward(params, optimizers, {}, 0, info)
        renders.sum().backward()
        m = info["means2d"]
        if packed:
            nnz = info["gaussian_ids"].shape[0]
            assert info["radii"].shape == (nnz, 2) and m.shape == (nnz, 2)
            assert info["gaussian_ids"].max() < n
        else:
            assert info["gaussian_ids"] is None
            assert info["radii"].shape == (C, n, 2) and m.shape == (C, n, 2)
        assert m.grad is not None and m.grad.shape == m.shape and m.grad.abs().sum() > 0
        assert m.absgrad.shape == m.shape
        assert (m.absgrad >= m.grad.abs() - 1e-9).all()


@pytest.mark.parametrize("device", devices)
@pytest.mark.parametrize("packed", [False, True])
def test_default_strategy_reads_2dgs_meta(device, packed):
    """key_for_gradient="gradient_2dgs" with rasterization_2dgs's meta (gsplat's 2DGS trainer):
    the state accumulates the normalised norms of meta["gradient_2dgs"].grad per visible pair."""
    from splatkit.rendering_2dgs import rasterization_2dgs

    params, optimizers, views, Ks, target = _scene(device, n=40)
    with torch.no_grad():
        params["scales"].add_(2.5)  # surfels large enough that the densify gradient is not 0
    strategy = DefaultStrategy(key_for_gradient="gradient_2dgs", refine_start_iter=10)
    state = strategy.initialize_state()
    renders, alphas, *_, info = rasterization_2dgs(
        params["means"], params["quats"], torch.exp(params["scales"]), torch.sigmoid(params["opacities"]),
        params["sh0"], views, Ks, W, H, sh_degree=0, packed=packed)
    strategy.step_pre_backward(params, optimizers, state, 0, info)
    torch.nn.functional.l1_loss(renders, target).backward()
    strategy.step_post_backward(params, optimizers, state, 0, info, packed=packed)
    g = info["gradient_2dgs"].grad.double().cpu() * torch.tensor([W / 2 * C, H / 2 * C], dtype=torch.float64)
    if packed:
        ids, norms = info["gaussian_ids"].cpu(), g.norm(dim=-1)
    else:
        vis = (info["radii"] > 0).all(-1).cpu()
        ids, norms = torch.where(vis)[1], g[vis].norm(dim=-1)
    expect = torch.zeros(40, dtype=torch.float64).index_add(0, ids, norms)
    assert expect.max() > 0
    torch.testing.assert_close(state["grad2d"].double().cpu(), expect, rtol=1e-5, atol=1e-9)


# ---------------------------------------------------------------------------------------------
# against gsplat 1.5.3 itself, where it is importable (its strategy code is plain torch on the CPU;
# its relocation kernel and covariance are CUDA-only, so those two come from splatkit / the
# float64 reference there: the formulas are checked above)


def _synthetic_info(n, C, seed, packed):
    g = torch.Generator().manual_seed(seed)
    radii = torch.randint(0, 4, (C, n, 2), generator=g, dtype=torch.int32)
    grad = torch.randn(C, n, 2, generator=g) * 1e-4
    vis = (radii > 0).all(-1)
    if packed:
        grad, radii, gids = grad[vis], radii[vis], torch.where(vis)[1]
    m = torch.zeros(grad.shape, requires_grad=True)
    m.grad, m.absgrad = grad, grad.abs() * 1.5
    return {"width": 40, "height": 30, "n_cameras": C, "radii": radii, "means2d": m,
            "gaussian_ids": gids if packed else None}


def _assert_same_run(pa, oa, pb, ob, tag):
    for k in pa:
        assert torch.equal(pa[k].detach(), pb[k].detach()), (tag, k)
        sa, sb = oa[k].state[pa[k]], ob[k].state[pb[k]]
        assert sa.keys() == sb.keys() and all(torch.equal(sa[kk], sb[kk]) for kk in sa), (tag, k)


@pytest.mark.parametrize("packed", [False, True])
def test_matches_gsplat_153(packed, monkeypatch):
    """Bitwise the same params, optimizer state and strategy state as gsplat 1.5.3's strategies
    over seeded runs. Two known differences are kept out: gsplat's opacity reset never fires (its
    test reads as a chained comparison; splatkit's is switched off here, past reset_every), and
    gsplat keeps one camera's 2D radius where several cameras see a Gaussian (the 2D case runs
    with one camera)."""
    gsplat = pytest.importorskip("gsplat")
    if getattr(gsplat, "__version__", "") != "1.5.3":
        pytest.skip(f"gsplat {gsplat.__version__} is not 1.5.3")
    import gsplat.strategy as G
    import gsplat.strategy.ops as Gops

    import splatkit.strategy.default as SD

    monkeypatch.setattr(SD, "reset_opa", lambda **kw: None)
    cases = [dict(), dict(absgrad=True), dict(revised_opacity=True),
             dict(refine_scale2d_stop_iter=30, grow_scale2d=0.04, prune_scale2d=0.07),
             dict(reset_every=8, pause_refine_after_reset=2, prune_scale3d=0.05)]
    for kw in cases:
        cfg = dict(refine_start_iter=2, refine_every=3, reset_every=20, prune_opa=0.05, grow_grad2d=5e-3)
        cfg.update(kw)
        a, b = G.DefaultStrategy(**cfg), DefaultStrategy(**cfg)
        (pa, oa), (pb, ob) = _gaussians(150, "cpu", seed=1), _gaussians(150, "cpu", seed=1)
        sa, sb = a.initialize_state(scene_scale=0.5), b.initialize_state(scene_scale=0.5)
        C = 1 if "grow_scale2d" in kw else 2
        for step in range(16):
            n = pa["means"].shape[0]
            for s, p, o, st in ((a, pa, oa, sa), (b, pb, ob, sb)):
                torch.manual_seed(step)
                s.step_post_backward(p, o, st, step, _synthetic_info(n, C, 100 + step, packed), packed=packed)
            _assert_same_run(pa, oa, pb, ob, (kw, step))
            assert all(torch.equal(sa[k], sb[k]) for k in sa if isinstance(sa[k], torch.Tensor))
        assert pb["means"].shape[0] != 150

    monkeypatch.setattr(Gops, "compute_relocation", ops.compute_relocation)
    monkeypatch.setattr(Gops, "quat_scale_to_covar_preci", lambda q, s, **kw: (covar_preci(q, s)[0], None))
    for cap in (10**6, 165):
        a, b = (M(cap_max=cap, refine_start_iter=1, refine_every=2, min_opacity=0.02)
                for M in (G.MCMCStrategy, MCMCStrategy))
        (pa, oa), (pb, ob) = _gaussians(150, "cpu", seed=2), _gaussians(150, "cpu", seed=2)
        with torch.no_grad():
            for p in (pa, pb):
                p["opacities"].mul_(3.0)  # some dead (<= 0.02)
        sa, sb = a.initialize_state(), b.initialize_state()
        for step in range(9):
            for s, p, o, st in ((a, pa, oa, sa), (b, pb, ob, sb)):
                torch.manual_seed(step)
                s.step_post_backward(p, o, st, step, {}, lr=1e-4)
            # the noise: splatkit's kernel against gsplat's torch expression (rounding apart)
            torch.testing.assert_close(pb["means"].detach(), pa["means"].detach(), rtol=1e-5, atol=1e-6)
            with torch.no_grad():
                pb["means"].copy_(pa["means"])
            _assert_same_run(pa, oa, pb, ob, ("mcmc", step))
        n = 150
        for _ in (2, 4, 6, 8):  # +5% per refinement, capped
            n = max(n, min(cap, int(1.05 * n)))
        assert pb["means"].shape[0] == n
