"""Spherical harmonics up to degree 4 (gsplat 1.5.3 evaluates degree 4 too)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import splatkit
import reference as ref


def _dirs(n=300, seed=0):
    return torch.randn(n, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def test_reference_basis_is_the_real_sh_with_condon_shortley_phase():
    """The reference's written-out basis against scipy's complex SH: for m < 0 sqrt(2) Im Y_l|m|,
    for m > 0 sqrt(2) Re Y_lm, with scipy's Condon-Shortley phase (the 3DGS convention)."""
    special = pytest.importorskip("scipy.special")
    d = torch.nn.functional.normalize(_dirs(), dim=-1)
    theta, phi = torch.arccos(d[:, 2]).numpy(), torch.atan2(d[:, 1], d[:, 0]).numpy()
    want = []
    for lvl in range(5):
        for m in range(-lvl, lvl + 1):
            y = special.sph_harm_y(lvl, abs(m), theta, phi)
            want.append(y.real if m == 0 else math.sqrt(2) * (y.imag if m < 0 else y.real))
    want = torch.from_numpy(np.stack(want, -1))
    eye = torch.eye(25, dtype=torch.float64)
    got = torch.stack([ref.sh_colors(4, d, eye[k][None, :, None].expand(len(d), 25, 1))[:, 0] for k in range(25)], -1)
    assert (got - want).abs().max() < 1e-12


@pytest.mark.parametrize("degree", [0, 1, 2, 3, 4])
def test_spherical_harmonics_match_reference(degree):
    dirs = _dirs(seed=degree)
    coeffs = torch.randn(300, 25, 3, generator=torch.Generator().manual_seed(10 + degree), dtype=torch.float64)
    ours = splatkit.spherical_harmonics(degree, dirs.float(), coeffs.float())
    assert (ours.double() - ref.sh_colors(degree, dirs, coeffs)).abs().max() < 1e-5
    # only the first (degree + 1)^2 coefficients count
    k = (degree + 1) ** 2
    assert torch.equal(ours, splatkit.spherical_harmonics(degree, dirs.float(), coeffs[:, :k].float()))


def test_degree_4_gradients_match_finite_differences():
    dirs = _dirs(20, seed=3).requires_grad_(True)
    coeffs = torch.randn(20, 25, 3, generator=torch.Generator().manual_seed(4), dtype=torch.float64).requires_grad_(True)
    # float64 through the basis itself (the public function takes float32, as gsplat's does)
    from splatkit.sh import sh_basis

    def colors(d, c):
        return (sh_basis(4, torch.nn.functional.normalize(d, dim=-1))[..., None] * c).sum(-2)

    assert torch.autograd.gradcheck(colors, (dirs, coeffs))
    d32, c32 = dirs.detach().float().requires_grad_(True), coeffs.detach().float().requires_grad_(True)
    splatkit.spherical_harmonics(4, d32, c32).sum().backward()
    d64, c64 = dirs.detach().clone().requires_grad_(True), coeffs.detach().clone().requires_grad_(True)
    colors(d64, c64).sum().backward()
    assert torch.allclose(d32.grad.double(), d64.grad, atol=1e-4) and torch.allclose(c32.grad.double(), c64.grad, atol=1e-5)


def test_degree_5_is_refused():
    with pytest.raises(ValueError, match=r"^degrees_to_use: expected an integer in 0..4"):
        splatkit.spherical_harmonics(5, torch.ones(2, 3), torch.ones(2, 36, 3))
