"""Camera models other than pinhole (gsplat's ``camera_model``), against the float64 reference."""

from __future__ import annotations

import pytest
import torch

import splatkit
from conftest import random_scene, to
import reference as ref
from test_rasterize_backward import _assert_grads_match, _grads, _weights

DIFF = ("means", "quats", "scales", "opacities", "colors", "viewmats")


#: focal lengths per model (pixels per world unit for ortho, pixels per radian for the fisheye)
FOCALS = {"ortho": ((20.0, 20.0), (25.0, 22.0)), "fisheye": ((60.0, 60.0), (55.0, 58.0))}


def scene(model: str, seed: int, n: int = 100):
    """A random scene seen by two cameras of ``model``."""
    sc = random_scene(seed, n=n, cameras=2, width=48, height=40)
    (f0x, f0y), (f1x, f1y) = FOCALS[model]
    sc["Ks"] = torch.tensor([[[f0x, 0, 24], [0, f0y, 20], [0, 0, 1]], [[f1x, 0, 22], [0, f1y, 21], [0, 0, 1]]])
    return sc


def _project(sc, device, model):
    d = to(sc, device)
    ours = splatkit.fully_fused_projection(d["means"], None, d["quats"], d["scales"], d["viewmats"], d["Ks"], 48, 40,
                                           calc_compensations=True, camera_model=model, opacities=d["opacities"])
    want = ref.project(*(sc[k].double() for k in ("means", "quats", "scales", "opacities", "viewmats", "Ks")), 48, 40,
                       calc_compensations=True, camera_model=model)
    return ours, want


@pytest.mark.parametrize("model", ["ortho", "fisheye"])
@pytest.mark.parametrize("packed", [True, False])
@pytest.mark.parametrize("mode", ["RGB+ED", "D"])
def test_rendering_matches_reference(device, model, packed, mode):
    sc = scene(model, 1)
    img, alpha, _ = splatkit.rasterization(**to(sc, device), camera_model=model, packed=packed, render_mode=mode)
    r_img, r_alpha, _ = ref.render(**sc, camera_model=model, render_mode=mode)
    assert (alpha.cpu().double() - r_alpha).abs().max() < 1e-4 and r_alpha.mean() > 0.2
    assert (img.cpu().double() - r_img).abs().max() < 1e-4
    # not the pinhole image
    pin, _, _ = ref.render(**sc, render_mode=mode)
    assert (pin - r_img).abs().max() > 0.1


@pytest.mark.parametrize("model", ["ortho", "fisheye"])
def test_projection_matches_reference(device, model):
    (radii, means2d, depths, conics, comps), want = _project(scene(model, 2), device, model)
    v = want["valid"]
    assert torch.equal(radii.cpu().long(), want["radii"]) and v.sum() > 50
    for ours, key in ((means2d, "means2d"), (depths, "depths"), (conics, "conics"), (comps, "comps")):
        assert (ours.cpu().double()[v] - want[key][v]).abs().max() < 1e-4 * (1 + want[key][v].abs().max())


def test_fisheye_projection_matches_reference_near_the_axis_too(device):
    """Means on and near the optical axis take the kernel's series branch (r^2 < 0.1 z^2)."""
    sc = scene("fisheye", 6)
    cam = torch.linalg.inv(sc["viewmats"][0].double())
    for i, off in enumerate((0.0, 1e-4, 0.02, 0.25, 0.35)):  # x / z
        sc["means"][10 + i] = (cam @ torch.tensor([off * 2.0, 0.5 * off * 2.0, 2.0, 1.0], dtype=torch.float64))[:3].float()
    (radii, means2d, depths, conics, _), want = _project(sc, device, "fisheye")
    v = want["valid"]
    assert v[0, 10:15].all() and v.sum() > 50
    assert (means2d.cpu().double()[v] - want["means2d"][v]).abs().max() < 1e-3
    assert ((conics.cpu().double()[v] - want["conics"][v]).abs() / (want["conics"][v].abs() + 1e-3)).max() < 1e-3


@pytest.mark.parametrize("model", ["ortho", "fisheye"])
@pytest.mark.parametrize("packed", [True, False])
def test_gradients_match_reference(device, model, packed):
    sc = scene(model, 3, n=80)
    kw = dict(camera_model=model, render_mode="RGB+ED", rasterize_mode="antialiased")
    w_img, w_alpha = _weights((2, 40, 48, 4), 1), _weights((2, 40, 48, 1), 2)
    ours = _grads(lambda d: splatkit.rasterization(**d, packed=packed, **kw), to(sc, device), DIFF, w_img, w_alpha)
    want = _grads(lambda d: ref.render(**d, **kw), {k: (v.double() if isinstance(v, torch.Tensor) else v)
                                                    for k, v in sc.items()}, DIFF, w_img, w_alpha)
    _assert_grads_match(ours, want)


def test_unknown_camera_model_is_named():
    with pytest.raises(ValueError, match=r"^camera_model: expected one of \('pinhole', 'ortho', 'fisheye'\), got 'ftheta'"):
        splatkit.rasterization(**scene("ortho", 4), camera_model="ftheta")
