"""gsplat 1.5.3's unscented-transform projection (``with_ut=True``) with OpenCV pinhole and fisheye
lens distortion, against the float64 reference of tests/reference_ut.py, the EWA projection in the
limit of small Gaussians, hand-computed distortion, and through ``rasterization``.

Tolerances (float32 kernel against float64): the UT's mean is p0 + sum_i w_i (p_i - p0) with
w_i = 1 / (2 (3 + lambda)) = 16.7 at gsplat's alpha = 0.1, so the float32 rounding of each
sigma point's pixel coordinates (about 2^-24 x 64 px = 4e-6 px) is amplified about 100-fold:
means2d agree to 2e-3 px. Conics (relative to the entry's largest) and compensations agree to
2e-3. Radii are compared exactly, except where the float64 value before the ceil lies within 1e-4
of an integer (counted, at most 1 % of the entries, and then off by at most 1).
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

import splatkit
from splatkit import UnscentedTransformParameters, fully_fused_projection_with_ut
from splatkit import _warp
from splatkit._warp import device_of, split_range
from splatkit.cameras import RollingShutterType

import reference_ut as ref_ut

W, H = 64, 48


def _rot(axis: tuple, angle: float) -> torch.Tensor:
    a = torch.tensor(axis, dtype=torch.float64)
    a = a / a.norm()
    K = torch.tensor([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]], dtype=torch.float64)
    return (torch.eye(3, dtype=torch.float64) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K).float()


def _scene(lead: tuple = (2,), C: int = 3, N: int = 200, seed: int = 0) -> dict:
    """Gaussians around z = 2.5 in front of C cameras per batch (turned and shifted a little):
    some behind the near plane, some outside the image, some large enough to leave it."""
    g = torch.Generator().manual_seed(seed)
    B = math.prod(lead)
    means = torch.randn(B, N, 3, generator=g) * torch.tensor([1.2, 1.0, 1.0]) + torch.tensor([0.0, 0.0, 2.5])
    scales = torch.exp(torch.randn(B, N, 3, generator=g) * 0.5) * 0.05
    vms = torch.eye(4).repeat(B, C, 1, 1)
    Ks = torch.zeros(B, C, 3, 3)
    for b in range(B):
        for c in range(C):
            vms[b, c, :3, :3] = _rot((0.3 * c - 0.2, 1.0, 0.1 * b), 0.12 * (c - 1) + 0.05 * b)
            vms[b, c, :3, 3] = torch.tensor([0.1 * c - 0.1, -0.05 * b, 0.1 * c])
            Ks[b, c] = torch.tensor([[40.0 + 3 * c, 0, 32.0 + c], [0, 42.0 - 2 * b, 24.0 - c], [0, 0, 1]])
    return dict(means=means.reshape(*lead, N, 3), quats=torch.randn(*lead, N, 4, generator=g),
                scales=scales.reshape(*lead, N, 3), opacities=(torch.rand(*lead, N, generator=g) * 0.95 + 0.02),
                viewmats=vms.reshape(*lead, C, 4, 4), Ks=Ks.reshape(*lead, C, 3, 3))


def _per_camera(base: list, lead: tuple, C: int) -> torch.Tensor:
    """Coefficients [*lead, C, k]: ``base`` scaled differently for each camera and batch."""
    B = math.prod(lead)
    f = 1.0 + 0.25 * torch.arange(B * C, dtype=torch.float32).reshape(*lead, C, 1)
    return torch.tensor(base, dtype=torch.float32) * f


def _amax(t: torch.Tensor) -> float:
    """The largest value of ``t`` (0 when empty)."""
    return float(t.max()) if t.numel() else 0.0


def _compare(out: tuple, ref: dict, calc_comp: bool = True) -> int:
    """Kernel outputs against the reference's (see the module docstring); returns how many radii
    sat at a ceil boundary."""
    radii, means2d, depths, conics, comps = out
    valid = (radii > 0).any(-1)
    assert torch.equal(valid, ref["valid"]), "culled entries differ"
    v = valid
    assert torch.equal(radii[~v], torch.zeros_like(radii[~v])) and not means2d[~v].any() and not conics[~v].any()
    raw = ref["radius_raw"][v]
    boundary = ((raw - raw.round()).abs() < 1e-4) & (raw.round() > 0)
    diff = (radii[v].long() - ref["radii"][v].long()).abs()
    assert _amax(diff[~boundary]) == 0
    assert _amax(diff[boundary]) <= 1
    n_boundary = int(boundary.sum())
    assert n_boundary <= max(1, v.sum().item() // 50)
    assert _amax((means2d.double() - ref["means2d"])[v].abs()) < 2e-3
    assert _amax((depths.double() - ref["depths"])[v].abs()) < 1e-5
    rc = ref["conics"][v]
    assert _amax((conics[v].double() - rc).abs() / rc.abs().amax(-1, keepdim=True)) < 2e-3
    if calc_comp:
        assert _amax((comps.double() - ref["compensations"])[v].abs()) < 2e-3
    else:
        assert comps is None
    return n_boundary


PINHOLE_RADIAL = [0.08, -0.04, 0.01, 0.02, -0.01, 0.004]
PINHOLE_TANGENTIAL = [0.006, -0.004]
PINHOLE_PRISM = [0.004, -0.002, -0.003, 0.001]

CASES = {
    "perfect_pinhole": dict(camera_model="pinhole"),
    "opencv_radial": dict(camera_model="pinhole", radial=PINHOLE_RADIAL),
    "opencv_all": dict(camera_model="pinhole", radial=PINHOLE_RADIAL, tangential=PINHOLE_TANGENTIAL,
                       prism=PINHOLE_PRISM),
    "opencv_tangential_prism": dict(camera_model="pinhole", tangential=PINHOLE_TANGENTIAL, prism=PINHOLE_PRISM),
    "opencv_any_sigma_valid": dict(camera_model="pinhole", radial=PINHOLE_RADIAL, tangential=PINHOLE_TANGENTIAL,
                                   require_all=False),
    "fisheye_equidistant": dict(camera_model="fisheye"),
    "fisheye_k1_k4": dict(camera_model="fisheye", radial=[-0.04, 0.008, -0.002, 0.0004]),
    "fisheye_any_sigma_valid": dict(camera_model="fisheye", radial=[-0.04, 0.008, -0.002, 0.0], require_all=False),
    # other sigma-point settings: wider points (alpha 0.5, kappa 1), no margin; beta - alpha^2 < 0
    "opencv_wide_sigma": dict(camera_model="pinhole", radial=PINHOLE_RADIAL, ut=dict(alpha=0.5, beta=1.0, kappa=1.0,
                                                                                  margin=0.0)),
    "fisheye_unit_alpha": dict(camera_model="fisheye", radial=[-0.04, 0.008, -0.002, 0.0004],
                               ut=dict(alpha=1.0, beta=0.0, kappa=0.0, margin=0.2), require_all=False),
}


@pytest.mark.parametrize("name", list(CASES))
def test_matches_reference(name, device):
    case = CASES[name]
    lead, C = (2,), 3
    sc = _scene(lead, C)
    coeffs = {k: (_per_camera(case[k], lead, C) if k in case else None) for k in ("radial", "tangential", "prism")}
    require_all = case.get("require_all", True)
    ut = case.get("ut", {})
    near = 0.3
    up = UnscentedTransformParameters(require_all_sigma_points_valid=require_all,
                                      **{("in_image_margin_factor" if k == "margin" else k): v for k, v in ut.items()})
    on = {k: (None if v is None else v.to(device)) for k, v in coeffs.items()}
    out = fully_fused_projection_with_ut(
        **{k: v.to(device) for k, v in sc.items()}, width=W, height=H, near_plane=near, calc_compensations=True,
        camera_model=case["camera_model"], ut_params=up, radial_coeffs=on["radial"], tangential_coeffs=on["tangential"],
        thin_prism_coeffs=on["prism"])
    assert out[0].device.type == device
    out = tuple(o.cpu() for o in out)
    assert out[0].shape == (*lead, C, 200, 2) and out[0].dtype == torch.int32
    assert out[1].shape == (*lead, C, 200, 2) and out[3].shape == (*lead, C, 200, 3) and out[4].shape == (*lead, C, 200)
    ref = ref_ut.project_ut(**sc, width=W, height=H, near_plane=near, camera_model=case["camera_model"],
                            radial_coeffs=coeffs["radial"], tangential_coeffs=coeffs["tangential"],
                            thin_prism_coeffs=coeffs["prism"], require_all=require_all, **ut)
    _compare(out, ref)
    # the scene exercises every culling rule: near plane, sigma points, and some Gaussians drawn
    depth = (sc["viewmats"][..., None, :3, :3] @ sc["means"][..., None, :, :, None]).squeeze(-1)[..., 2] \
        + sc["viewmats"][..., None, 2, 3]
    assert int((depth < near).sum()) > 5
    assert int((~ref["ut_ok"] & (depth >= near)).sum()) > 20
    assert int(ref["valid"].sum()) > 300


def _end_of_frame(viewmats: torch.Tensor, seed: int = 5) -> torch.Tensor:
    """The poses a moving camera reaches by the end of the frame: a few cm and degrees away."""
    from scipy.spatial.transform import Rotation

    g = torch.Generator().manual_seed(seed)
    flat = viewmats.reshape(-1, 4, 4).double()
    turn = torch.from_numpy(Rotation.from_rotvec(torch.randn(len(flat), 3, generator=g).numpy() * 0.05).as_matrix())
    out = flat.clone()
    out[:, :3, :3] = turn @ flat[:, :3, :3]
    out[:, :3, 3] = flat[:, :3, 3] + torch.randn(len(flat), 3, generator=g, dtype=torch.float64) * 0.05
    return out.float().reshape(viewmats.shape)


@pytest.mark.parametrize("rs,camera_model", [
    (RollingShutterType.ROLLING_TOP_TO_BOTTOM, "pinhole"), (RollingShutterType.ROLLING_LEFT_TO_RIGHT, "pinhole"),
    (RollingShutterType.ROLLING_BOTTOM_TO_TOP, "fisheye"), (RollingShutterType.ROLLING_RIGHT_TO_LEFT, "pinhole")])
def test_rolling_shutter_matches_reference(rs, camera_model, device):
    """Each sigma point at the pose of its read-out time (gsplat's 10 fixed-point steps), depth
    at mid-frame: against the float64 reference, whose poses come from scipy's rotation vectors."""
    lead, C = (2,), 3
    sc = _scene(lead, C)
    vrs = _end_of_frame(sc["viewmats"])
    radial = _per_camera(PINHOLE_RADIAL if camera_model == "pinhole" else [-0.04, 0.008, -0.002, 0.0004], lead, C)
    out = fully_fused_projection_with_ut(
        **{k: v.to(device) for k, v in sc.items()}, width=W, height=H, near_plane=0.3, calc_compensations=True,
        camera_model=camera_model, radial_coeffs=radial.to(device), rolling_shutter=rs, viewmats_rs=vrs.to(device))
    out = [o.cpu() for o in out]
    ref = ref_ut.project_ut(**sc, width=W, height=H, near_plane=0.3, camera_model=camera_model, radial_coeffs=radial,
                            rolling_shutter=rs.value, viewmats_rs=vrs)
    # A sigma point whose image lands on a row (column) boundary may be read out one row later in
    # float32 than in float64 (gsplat's floor of the image point): a jump of one row's motion. At
    # most 1% of the entries, each by less than half a pixel; every other entry as the reference.
    valid = (out[0] > 0).any(-1) & ref["valid"]
    jump = valid & ((out[1].double() - ref["means2d"]).abs().amax(-1) > 2e-3)
    assert int(jump.sum()) <= max(2, int(valid.sum()) // 100)
    assert _amax((out[1].double() - ref["means2d"]).abs()[jump]) < 0.5
    for i, k in ((0, "radii"), (1, "means2d"), (3, "conics"), (4, "compensations")):
        out[i][jump] = ref[k][jump].to(out[i].dtype)
    _compare(tuple(out), ref)
    assert int(ref["valid"].sum()) > 300
    glob = ref_ut.project_ut(**sc, width=W, height=H, near_plane=0.3, camera_model=camera_model, radial_coeffs=radial)
    both = ref["valid"] & glob["valid"]
    assert float((ref["means2d"] - glob["means2d"])[both].abs().max()) > 1.0  # the shutter moves the images


def test_rolling_shutter_without_motion_is_the_global_shutter():
    sc = _scene((), 2)
    glob = fully_fused_projection_with_ut(**sc, width=W, height=H, calc_compensations=True)
    still = fully_fused_projection_with_ut(**sc, width=W, height=H, calc_compensations=True,
                                           rolling_shutter=RollingShutterType.ROLLING_TOP_TO_BOTTOM,
                                           viewmats_rs=sc["viewmats"].clone())
    assert torch.equal(glob[0], still[0])
    for a, b in zip(glob[1:], still[1:]):  # (world-space sigma points: float32 rounding, as _compare allows)
        torch.testing.assert_close(b, a, atol=2e-3, rtol=2e-3)


def ftheta_params(reference: str) -> splatkit.FThetaCameraDistortionParameters:
    """An ftheta camera for the 64 x 48 test images (about 58 px per radian, a little barrel):
    delta(theta) and theta(delta) each fitted (degree 5, numpy) as the other's inverse."""
    import numpy as np

    theta = np.linspace(0.0, 1.2, 400)
    delta = 58.0 * theta - 3.0 * theta ** 3 + 0.4 * theta ** 5
    a2p = (0.0, 58.0, 0.0, -3.0, 0.0, 0.4)
    p2a = tuple(float(c) for c in np.polynomial.polynomial.polyfit(delta, theta, 5))
    return splatkit.FThetaCameraDistortionParameters(
        reference_poly=splatkit.FThetaPolynomialType[reference], pixeldist_to_angle_poly=p2a,
        angle_to_pixeldist_poly=a2p, max_angle=1.1, linear_cde=(0.998, 2e-3, -1e-3))


@pytest.mark.parametrize("reference", ["ANGLE_TO_PIXELDIST", "PIXELDIST_TO_ANGLE"])
def test_ftheta_matches_reference(reference, device):
    lead, C = (2,), 3
    sc = _scene(lead, C)
    ft = ftheta_params(reference)
    out = fully_fused_projection_with_ut(**{k: v.to(device) for k, v in sc.items()}, width=W, height=H, near_plane=0.3,
                                         calc_compensations=True, camera_model="ftheta", ftheta_coeffs=ft)
    out = tuple(o.cpu() for o in out)
    ref = ref_ut.project_ut(**sc, width=W, height=H, near_plane=0.3, camera_model="ftheta", ftheta=ft)
    assert int(ref["valid"].sum()) > 300
    if reference == "PIXELDIST_TO_ANGLE":
        # gsplat's inversion counts as converged only after a step below 1e-6 px, which float32
        # reaches for small pixel distances only (a float32 ulp is 2e-6 at 30 px): such sigma
        # points are invalid here and valid in float64. Entries valid here must be valid and
        # equal there; the rest are culled as the float32 rule says.
        kept = (out[0] > 0).any(-1)
        assert not (kept & ~ref["valid"]).any()
        assert int(kept.sum()) > 200
        ref = dict(ref, valid=kept)
        for k in ("radii", "means2d", "depths", "conics", "compensations"):
            ref[k] = torch.where(kept.reshape(kept.shape + (1,) * (ref[k].dim() - kept.dim())), ref[k],
                                 torch.zeros_like(ref[k]))
    _compare(out, ref)
    # the max_angle clamp and an unconverged inversion are both exercised by a wide-angle scene
    ewa = fully_fused_projection_with_ut(**sc, width=W, height=H, near_plane=0.3)
    both = (out[0] > 0).any(-1) & (ewa[0] > 0).any(-1)
    assert float((out[1] - ewa[1])[both].abs().max()) > 1.0  # not the pinhole


def test_ftheta_parameters_are_checked():
    sc = _scene((), 1, N=10)
    good = ftheta_params("ANGLE_TO_PIXELDIST")
    cases = [
        (dict(camera_model="ftheta"), r"^ftheta_coeffs: the ftheta camera needs"),
        (dict(camera_model="pinhole", ftheta_coeffs=good), r"^ftheta_coeffs: only for camera_model='ftheta'"),
        (dict(camera_model="ftheta", ftheta_coeffs=object()), r"^ftheta_coeffs: expected an FThetaCameraDistortion"),
        (dict(camera_model="ftheta", ftheta_coeffs=dataclasses.replace(good, linear_cde=(1.0, 0.0))),
         r"^ftheta_coeffs.linear_cde: expected 3 finite numbers"),
        (dict(camera_model="ftheta", ftheta_coeffs=dataclasses.replace(good, max_angle=float("nan"))),
         r"^ftheta_coeffs.max_angle: expected 1 finite"),
        (dict(camera_model="ftheta", ftheta_coeffs=dataclasses.replace(good, reference_poly="forward")),
         r"^ftheta_coeffs.reference_poly: expected an FThetaPolynomialType"),
        (dict(camera_model="ftheta", ftheta_coeffs=dataclasses.replace(good, linear_cde=(1.0, 1.0, 1.0))),
         r"^ftheta_coeffs.linear_cde: the affine"),
        (dict(camera_model="ftheta", ftheta_coeffs=good, radial_coeffs=torch.zeros(1, 6)),
         r"^radial_coeffs: not used by the ftheta"),
    ]
    for change, match in cases:
        with pytest.raises(ValueError, match=match):
            fully_fused_projection_with_ut(**sc, width=W, height=H, **change)
    with pytest.raises(ValueError, match=r"^ftheta_coeffs: the ftheta camera needs with_ut=True"):
        splatkit.rasterization(**sc, colors=torch.rand(10, 3), width=W, height=H, camera_model="ftheta",
                               ftheta_coeffs=good)


def test_no_batch_dims_no_opacities_and_radius_clip():
    sc = _scene((1,), 2, 150, seed=3)
    sc = {k: v[0] for k, v in sc.items()}
    sc["opacities"] = None
    kw = dict(width=W, height=H, radius_clip=2.0, eps2d=0.1, far_plane=3.5)
    rad = _per_camera(PINHOLE_RADIAL, (), 2)
    out = fully_fused_projection_with_ut(**sc, **kw, radial_coeffs=rad)
    assert out[4] is None and out[0].shape == (2, 150, 2)
    ref = ref_ut.project_ut(**sc, **kw, radial_coeffs=rad)
    _compare(out, ref, calc_comp=False)
    v = ref["valid"]
    assert bool((ref["radii"][v] > 2).any(-1).all()) and bool((ref["depths"][v] <= 3.5).all())
    # the clip and far plane did cull: without them more entries are drawn
    more = ref_ut.project_ut(**sc, width=W, height=H, eps2d=0.1, radial_coeffs=rad)["valid"]
    assert int(more.sum()) > int(v.sum()) + 10


def test_batch_dims_of_two():
    lead, C = (2, 1), 2
    sc = _scene(lead, C, 80, seed=5)
    rad, tan = _per_camera(PINHOLE_RADIAL, lead, C), _per_camera(PINHOLE_TANGENTIAL, lead, C)
    out = fully_fused_projection_with_ut(**sc, width=W, height=H, calc_compensations=True, radial_coeffs=rad,
                                         tangential_coeffs=tan)
    assert out[0].shape == (2, 1, 2, 80, 2)
    _compare(out, ref_ut.project_ut(**sc, width=W, height=H, radial_coeffs=rad, tangential_coeffs=tan))
    # batch b sees only its own Gaussians: each batch alone gives the same entries
    for b in range(2):
        one = fully_fused_projection_with_ut(**{k: v[b, 0] for k, v in sc.items()}, width=W, height=H,
                                             calc_compensations=True, radial_coeffs=rad[b, 0],
                                             tangential_coeffs=tan[b, 0])
        for x, y in zip(out, one):
            assert torch.equal(x[b, 0], y)


def _one(mean, scale=(0.01, 0.01, 0.01), quat=(1.0, 0.0, 0.0, 0.0), opacity=None, f=40.0):
    """One Gaussian and one identity camera (fx = fy = f, centre (W / 2, H / 2))."""
    return dict(means=torch.tensor([mean]), quats=torch.tensor([quat]), scales=torch.tensor([scale]),
                opacities=None if opacity is None else torch.tensor([opacity]), viewmats=torch.eye(4)[None],
                Ks=torch.tensor([[[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]]]))


def _drawn(out) -> bool:
    return bool((out[0] > 0).any())


def test_near_and_far_plane_cull_by_the_mean():
    for z, near, far, drawn in ((1.0, 0.5, 2.0, True), (0.4, 0.5, 2.0, False), (2.5, 0.5, 2.0, False),
                                (0.45, 0.4, 2.0, True)):
        sc = _one((0.0, 0.0, z), scale=(0.01, 0.01, 0.01))
        out = fully_fused_projection_with_ut(**sc, width=W, height=H, near_plane=near, far_plane=far)
        assert _drawn(out) == drawn, (z, near, far)
        assert _drawn(out) == bool(ref_ut.project_ut(**sc, width=W, height=H, near_plane=near,
                                                    far_plane=far)["valid"].any())
        if drawn:
            assert out[2][0, 0].item() == pytest.approx(z, rel=1e-6)


def test_out_of_image_and_sigma_point_rules():
    # pixels per world unit at z = 4, f = 40: 10; the image plus its 10 % margin spans u in [-6.4, 70.4)
    z = 4.0
    inside_margin = ((66.0 - 32.0) / 10.0 * z / z, 0.0, z)  # u = 66: beyond the image, inside the margin
    for mean, scale, all_drawn, any_drawn in (
        ((0.0, 0.0, z), (0.05, 0.05, 0.05), True, True),  # centred, small
        ((20.0, 0.0, z), (0.05, 0.05, 0.05), False, False),  # far outside the image
        (inside_margin, (0.05, 0.05, 0.05), True, True),  # mean beyond the edge; its box reaches in
        (inside_margin, (4.0, 0.05, 0.05), False, True),  # the +x sigma point (u = 66 + 6.9) leaves the margin
        ((0.0, 0.0, 0.5), (0.05, 0.05, 4.0), False, True),  # the -z sigma point (z = 0.5 - 0.69) is behind
    ):
        sc = _one(mean, scale)
        for require_all, want in ((True, all_drawn), (False, any_drawn)):
            up = UnscentedTransformParameters(require_all_sigma_points_valid=require_all)
            out = fully_fused_projection_with_ut(**sc, width=W, height=H, ut_params=up)
            ref = ref_ut.project_ut(**sc, width=W, height=H, require_all=require_all)
            assert _drawn(out) == want == bool(ref["valid"].any()), (mean, scale, require_all)
            if want:
                _compare((*out[:4], None), ref, calc_comp=False)


def test_radial_flip_rule():
    # icD = 1 + k1 r2 (k1 < 0): at x / z = 0.7 the point still lands in the image, yet icD <= 0.8
    # marks it invalid (too close to flipping), unless the distortion is mild
    sc = _one((0.7 * 3.0, 0.0, 3.0), scale=(0.002, 0.002, 0.002))
    for k1, drawn in ((-0.5, False), (-0.1, True)):
        rad = torch.tensor([[k1, 0, 0, 0, 0, 0]])
        out = fully_fused_projection_with_ut(**sc, width=W, height=H, radial_coeffs=rad)
        u = 40.0 * 0.7 * (1 + k1 * 0.49) + 32.0
        assert 0 < u < W
        assert _drawn(out) == drawn
        assert bool(ref_ut.project_ut(**sc, width=W, height=H, radial_coeffs=rad)["valid"].any()) == drawn


@pytest.mark.parametrize("k", [
    (-0.3, 0.0, 0.0, 0.0),  # theta_d' = 1 - 0.9 t^2: linear in t^2
    (-0.3, 0.02, 0.0, 0.0),  # quadratic in t^2
    (-0.1, 0.02, -0.05, 0.0),  # cubic, one real root
    (-0.304, 0.03, -0.00116, 0.0),  # cubic, one real root, from a negative cube root
    (0.1, -0.2, 0.02, 0.0),  # cubic, three real roots
    (-0.3, 0.0, 0.0, 0.001),  # k4 != 0: Newton's search
])
def test_fisheye_max_angle_clamp(k):
    # Where theta_d = theta (1 + k1 theta^2 + ... + k4 theta^8) peaks below the cap max(R / fx,
    # R / fy) = 40 / 20 = 2, angles beyond the peak are clamped onto its circle: two such points
    # land on one image point, r = f theta_d(peak) from the centre (the peak from numpy's roots).
    f = 20.0
    rad = torch.tensor([k])
    peak = ref_ut.fisheye_max_angle(rad[0], f, f, W / 2, H / 2, W, H)
    assert 0.9 < peak < 1.3
    r_px = f * peak * (1 + k[0] * peak ** 2 + k[1] * peak ** 4 + k[2] * peak ** 6 + k[3] * peak ** 8)
    for angle in (peak + 0.1, peak + 0.25):
        sc = _one((math.sin(angle), 0.0, math.cos(angle)), scale=(0.01, 0.01, 0.01), f=f)
        out = fully_fused_projection_with_ut(**sc, width=W, height=H, camera_model="fisheye", radial_coeffs=rad)
        assert _drawn(out)
        assert out[1][0, 0, 0].item() == pytest.approx(W / 2 + r_px, abs=2e-3)
        ref = ref_ut.project_ut(**sc, width=W, height=H, camera_model="fisheye", radial_coeffs=rad)
        _compare((*out[:4], None), ref, calc_comp=False)
    # below the peak the point moves on
    sc = _one((math.sin(peak - 0.2), 0.0, math.cos(peak - 0.2)), f=f)
    out = fully_fused_projection_with_ut(**sc, width=W, height=H, camera_model="fisheye", radial_coeffs=rad)
    assert out[1][0, 0, 0].item() < W / 2 + r_px - 0.05


def test_fisheye_point_on_the_axis_is_valid():
    # gsplat replaces |(x, y)| = 0 by float32's epsilon before theta = atan2(|(x, y)|, z), so a
    # point on the optical axis has theta_d / |(x, y)| = 1 / z > 0: valid, at the principal point.
    # The +-z sigma points of a Gaussian centred on the axis lie on it too.
    rad = torch.tensor([[-0.04, 0.008, -0.002, 0.0004]])
    for mean, scale in (((0.0, 0.0, 2.0), (0.05, 0.05, 0.05)), ((0.0, 0.0, 0.5), (0.05, 0.05, 4.0))):
        sc = _one(mean, scale)
        for require_all in (True, False):
            if require_all and scale[2] > 1.0:
                continue  # its -z sigma point is behind the camera
            up = UnscentedTransformParameters(require_all_sigma_points_valid=require_all)
            out = fully_fused_projection_with_ut(**sc, width=W, height=H, camera_model="fisheye", radial_coeffs=rad,
                                                 ut_params=up)
            assert _drawn(out), (mean, require_all)
            ref = ref_ut.project_ut(**sc, width=W, height=H, camera_model="fisheye", radial_coeffs=rad,
                                    require_all=require_all)
            _compare((*out[:4], None), ref, calc_comp=False)
            if scale[2] < 1.0:  # symmetric about the axis: the mean is the principal point
                assert out[1][0, 0].tolist() == pytest.approx([W / 2, H / 2], abs=2e-3)
            else:  # the -z sigma point, behind the camera, counts at (0, 0) with weight 1 / (2 (3 + lambda))
                w0, wi = -2.97 / 0.03, 1 / 0.06
                assert out[1][0, 0].tolist() == pytest.approx([(w0 + 5 * wi) * W / 2, (w0 + 5 * wi) * H / 2],
                                                              rel=1e-3)


def test_fisheye_max_angle_with_k4_is_the_root_newton_reaches_from_1_57():
    # d theta_d / d theta = (1 - x / 0.81) (1 - x / 2.25) (1 + 0.1 x^2), x = theta^2: theta_d peaks
    # at 0.9 and has a minimum at 1.5. gsplat's Newton search from 1.57 (k4 != 0) settles on 1.5,
    # not on the smallest root: a point at 1.2 is not clamped, one at 1.55 is clamped onto 1.5.
    q = [1.0, -1 / 0.81 - 1 / 2.25, 1 / (0.81 * 2.25) + 0.1, -0.1 / 0.81 - 0.1 / 2.25, 0.1 / (0.81 * 2.25)]
    rad = torch.tensor([[q[1] / 3, q[2] / 5, q[3] / 7, q[4] / 9]])
    k = rad[0].double().tolist()
    f = 20.0  # the cap max(R / fx, R / fy) is 2
    assert ref_ut.fisheye_max_angle(rad[0], f, f, W / 2, H / 2, W, H) == pytest.approx(1.5, abs=1e-5)

    def theta_d(t: float) -> float:
        return t * (1 + k[0] * t ** 2 + k[1] * t ** 4 + k[2] * t ** 6 + k[3] * t ** 8)

    assert theta_d(1.2) < theta_d(0.9) - 0.05  # clamping at 0.9 would move the point outwards
    for angle, clamped in ((1.2, 1.2), (1.55, 1.5)):
        sc = _one((math.sin(angle), 0.0, math.cos(angle)), scale=(0.002, 0.002, 0.002), f=f)
        out = fully_fused_projection_with_ut(**sc, width=W, height=H, camera_model="fisheye", radial_coeffs=rad)
        assert _drawn(out)
        assert out[1][0, 0, 0].item() == pytest.approx(W / 2 + f * theta_d(clamped), abs=2e-3), angle
        ref = ref_ut.project_ut(**sc, width=W, height=H, camera_model="fisheye", radial_coeffs=rad)
        _compare((*out[:4], None), ref, calc_comp=False)


@pytest.mark.parametrize("camera_model", ["pinhole", "fisheye"])
def test_small_gaussians_tend_to_the_ewa_projection(camera_model):
    # With no distortion the camera models are splatkit's pinhole and equidistant fisheye. For an
    # isotropic sigma = 0.01 at z >= 2 (about 0.2 px) the UT's second-order terms are of order
    # (sigma / z)^2 ~ 2.5e-5 relative: its mean moves by < 1e-3 px from the EWA one (plus the
    # float32 noise above), its covariance by < 1e-3 relative. Without opacities both bound the
    # radii by 3.33 sqrt of the diagonal, so they agree but at ceil boundaries.
    g = torch.Generator().manual_seed(1)
    N = 300
    means = torch.randn(N, 3, generator=g) * torch.tensor([0.5, 0.4, 0.3]) + torch.tensor([0.0, 0.0, 2.5])
    quats = torch.randn(N, 4, generator=g)
    scales = torch.full((N, 3), 0.01)
    vm, K = torch.eye(4)[None], torch.tensor([[[40.0, 0, 32], [0, 42.0, 24], [0, 0, 1]]])
    kw = dict(width=W, height=H, calc_compensations=True, camera_model=camera_model)
    ut = fully_fused_projection_with_ut(means, quats, scales, None, vm, K, **kw)
    ewa = splatkit.fully_fused_projection(means, None, quats, scales, vm, K, **kw)
    v = (ut[0] > 0).all(-1)
    assert torch.equal(v, (ewa[0] > 0).all(-1)) and int(v.sum()) > 200
    assert (ut[1] - ewa[1])[v].abs().max() < 2e-3
    assert (ut[2] - ewa[2])[v].abs().max() < 1e-6
    assert ((ut[3] - ewa[3]).abs() / ewa[3].abs().amax(-1, keepdim=True))[v].max() < 2e-3
    assert (ut[4] - ewa[4])[v].abs().max() < 2e-3
    assert int((ut[0] != ewa[0])[v].any(-1).sum()) <= 3
    # larger Gaussians: the UT and the linearisation part ways (the comparison above can fail)
    big = fully_fused_projection_with_ut(means, quats, scales * 30, None, vm, K, **kw)
    big_ewa = splatkit.fully_fused_projection(means, None, quats, scales * 30, vm, K, **kw)
    vb = (big[0] > 0).all(-1) & (big_ewa[0] > 0).all(-1)
    assert (big[1] - big_ewa[1])[vb].abs().max() > 0.1


def test_distorted_mean_of_a_tiny_gaussian_is_the_distorted_point():
    # camera point (0.6, -0.4, 2): x' = 0.3, y' = -0.2, r2 = 0.13, written out by hand
    x, y = 0.3, -0.2
    r2 = x * x + y * y
    radial, tangential, prism = [0.3, -0.1, 0.02, 0.05, -0.02, 0.01], [0.02, -0.015], [0.01, -0.005, 0.008, 0.003]
    k1, k2, k3, k4, k5, k6 = radial
    p1, p2 = tangential
    s1, s2, s3, s4 = prism
    icd = (1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3) / (1 + k4 * r2 + k5 * r2 ** 2 + k6 * r2 ** 3)
    xd = x * icd + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r2 ** 2
    yd = y * icd + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + s3 * r2 + s4 * r2 ** 2
    sc = _one((0.6, -0.4, 2.0), scale=(1e-4, 1e-4, 1e-4))
    out = fully_fused_projection_with_ut(
        **sc, width=W, height=H, radial_coeffs=torch.tensor([radial]), tangential_coeffs=torch.tensor([tangential]),
        thin_prism_coeffs=torch.tensor([prism]))
    assert _drawn(out)
    assert out[1][0, 0].tolist() == pytest.approx([40 * xd + 32, 40 * yd + 24], abs=2e-3)
    # and differs from the undistorted point by far more than that
    assert math.dist(out[1][0, 0].tolist(), [40 * x + 32, 40 * y + 24]) > 0.1

    # fisheye: theta = atan(|(x, y)| / z), r_d = theta (1 + k1 theta^2 + ... + k4 theta^8)
    k = [-0.04, 0.008, -0.002, 0.0004]
    rho = math.hypot(0.6, -0.4)
    th = math.atan2(rho, 2.0)
    rd = th * (1 + k[0] * th ** 2 + k[1] * th ** 4 + k[2] * th ** 6 + k[3] * th ** 8)
    out = fully_fused_projection_with_ut(**sc, width=W, height=H, camera_model="fisheye",
                                         radial_coeffs=torch.tensor([k]))
    assert out[1][0, 0].tolist() == pytest.approx([40 * rd * 0.6 / rho + 32, 40 * rd * -0.4 / rho + 24], abs=2e-3)
    assert abs(out[1][0, 0, 0].item() - (40 * th * 0.6 / rho + 32)) > 0.05  # k moved it


def test_outputs_are_detached_and_deterministic():
    sc = _scene((1,), 2, 60, seed=7)
    sc = {k: v.requires_grad_(True) if v.is_floating_point() else v for k, v in sc.items()}
    rad = _per_camera(PINHOLE_RADIAL, (1,), 2).requires_grad_(True)
    a = fully_fused_projection_with_ut(**sc, width=W, height=H, calc_compensations=True, radial_coeffs=rad)
    b = fully_fused_projection_with_ut(**sc, width=W, height=H, calc_compensations=True, radial_coeffs=rad)
    for x, y in zip(a, b):
        assert not x.requires_grad and torch.equal(x, y)


def test_cpu_launch_is_split_and_threads_change_nothing(monkeypatch):
    sc = _scene((2,), 3, 2200, seed=2)  # 13 200 entries: three pieces at three threads
    rad = _per_camera(PINHOLE_RADIAL, (2,), 3)
    dims: list[int] = []
    real = _warp.launch

    def counting(kernel, dim, *args, **kwargs):
        if kernel.key == "projection_ut_kernel":
            dims.append(dim)
        return real(kernel, dim, *args, **kwargs)

    def run(threads: int) -> tuple:
        monkeypatch.setenv("SPLATKIT_CPU_THREADS", str(threads))
        try:
            return fully_fused_projection_with_ut(**sc, width=W, height=H, calc_compensations=True, radial_coeffs=rad)
        finally:
            monkeypatch.delenv("SPLATKIT_CPU_THREADS")

    monkeypatch.setattr(_warp, "launch", counting)
    one = run(1)
    dims.clear()
    three = run(3)
    monkeypatch.setenv("SPLATKIT_CPU_THREADS", "3")
    assert len(split_range(13_200, device_of(torch.zeros(1)))) == 3
    monkeypatch.delenv("SPLATKIT_CPU_THREADS")
    assert len(dims) == 3 and sum(dims) == 13_200
    for x, y in zip(one, three):
        assert torch.equal(x, y)


# --------------------------------------------------------------------------------------------
# rasterization(with_ut=True)
# --------------------------------------------------------------------------------------------


def _render_scene(n: int = 60, seed: int = 0, scale: float = 0.06) -> dict:
    g = torch.Generator().manual_seed(seed)
    C = 2
    vms = torch.eye(4).repeat(C, 1, 1)
    vms[1, :3, :3] = _rot((0.0, 1.0, 0.0), 0.1)
    vms[1, 0, 3] = 0.2
    return dict(means=torch.randn(n, 3, generator=g) * torch.tensor([0.5, 0.4, 0.3]) + torch.tensor([0.0, 0.0, 2.5]),
                quats=torch.randn(n, 4, generator=g), scales=torch.rand(n, 3, generator=g) * scale + 0.01,
                opacities=torch.rand(n, generator=g) * 0.8 + 0.1, colors=torch.rand(n, 3, generator=g),
                viewmats=vms, Ks=torch.tensor([[40.0, 0, 32], [0, 42.0, 24], [0, 0, 1]]).expand(C, 3, 3).contiguous(),
                width=W, height=H)


@pytest.mark.parametrize("camera_model", ["pinhole", "fisheye"])
def test_rasterization_zero_distortion_matches_the_ewa_render(camera_model, device):
    # Small Gaussians (sigma <= 0.07 at z ~ 2.5, up to ~1 px): the UT's 2D Gaussians sit up to
    # ~0.02 px from the EWA ones (its second-order term) with covariances ~1e-3 relative apart.
    # "antialiased" has both kernels tighten radii by opacity x compensation (gsplat's UT kernel
    # does so in every mode), so the footprints agree; a 0.02 px shift of a ~1 px Gaussian moves
    # alpha by < 1e-2 (colours alike; the depth channel, depth ~2.5 times alpha, by < 3e-2).
    sc = {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in _render_scene().items()}
    zeros = dict(radial_coeffs=torch.zeros(2, 6 if camera_model == "pinhole" else 4, device=device))
    if camera_model == "pinhole":
        zeros.update(tangential_coeffs=torch.zeros(2, 2, device=device), thin_prism_coeffs=torch.zeros(2, 4, device=device))
    kw = dict(packed=False, camera_model=camera_model, rasterize_mode="antialiased", render_mode="RGB+D")
    img, alpha, meta = splatkit.rasterization(**sc, **kw, with_ut=True, **zeros)
    img0, alpha0, meta0 = splatkit.rasterization(**sc, **kw)
    assert torch.isfinite(img).all() and float(alpha.max()) > 0.5
    assert torch.equal(meta["radii"], meta0["radii"])
    assert (img[..., :3] - img0[..., :3]).abs().max() < 1e-2 and (alpha - alpha0).abs().max() < 1e-2
    assert (img[..., 3] - img0[..., 3]).abs().max() < 3e-2
    assert (img - img0).abs().mean() < 1e-3
    for k in ("radii", "means2d", "depths", "conics", "opacities", "tiles_per_gauss", "isect_ids", "flatten_ids",
              "isect_offsets"):
        assert k in meta
    assert meta["radii"].shape == (2, 60, 2) and meta["camera_ids"] is None


def test_rasterization_with_distortion_renders_and_differs():
    sc = _render_scene(seed=1)
    rad = torch.tensor([[0.3, 0.05, 0.0, 0.0, 0.0, 0.0], [-0.2, 0.02, 0.0, 0.01, 0.0, 0.0]])
    img, alpha, meta = splatkit.rasterization(**sc, packed=False, with_ut=True, radial_coeffs=rad,
                                              tangential_coeffs=torch.tensor([[0.01, 0.0], [0.0, -0.01]]))
    img0, _, _ = splatkit.rasterization(**sc, packed=False, with_ut=True)
    assert torch.isfinite(img).all() and float(alpha.max()) > 0.5
    assert (img - img0).abs().max() > 0.1  # the distortion moved the Gaussians
    # the meta holds the UT projection of the same call
    out = fully_fused_projection_with_ut(sc["means"], sc["quats"], sc["scales"], sc["opacities"], sc["viewmats"],
                                         sc["Ks"], W, H, radial_coeffs=rad,
                                         tangential_coeffs=torch.tensor([[0.01, 0.0], [0.0, -0.01]]))
    assert torch.equal(meta["radii"], out[0]) and torch.equal(meta["means2d"], out[1])
    # batched, per-camera colours, fisheye with coefficients and SH colours
    scb = {k: (torch.stack([v, v.flip(0)]) if isinstance(v, torch.Tensor) else v) for k, v in sc.items()}
    sh = torch.randn(2, 60, 4, 3) * 0.3
    scb["colors"] = sh
    img_b, alpha_b, meta_b = splatkit.rasterization(**scb, sh_degree=1, packed=False, with_ut=True,
                                                    camera_model="fisheye",
                                                    radial_coeffs=torch.tensor([0.02, -0.01, 0.0, 0.0]).repeat(2, 2, 1))
    assert img_b.shape == (2, 2, H, W, 3) and torch.isfinite(img_b).all() and float(alpha_b.max()) > 0.5


def test_rasterization_gradients_reach_colors_and_opacities_not_means():
    sc = _render_scene(n=30, seed=2)
    rad = torch.tensor([[0.1, -0.02, 0.0, 0.0, 0.0, 0.0]]).repeat(2, 1)
    leaf = {k: sc[k].clone().requires_grad_(True) for k in ("means", "quats", "scales", "opacities", "colors")}
    w = torch.randn(2, H, W, 3, generator=torch.Generator().manual_seed(0))

    def loss(colors: torch.Tensor) -> torch.Tensor:
        img, _, _ = splatkit.rasterization(**{**sc, **leaf, "colors": colors}, packed=False, with_ut=True,
                                           radial_coeffs=rad)
        return (img * w).sum()

    loss(leaf["colors"]).backward()
    for k in ("means", "quats", "scales"):
        assert leaf[k].grad is None
    g_op = leaf["opacities"].grad
    assert g_op is not None and torch.isfinite(g_op).all() and g_op.abs().max() > 0
    g = leaf["colors"].grad
    # the image is linear in the colours: central differences are exact up to float32 rounding
    h = 0.05
    with torch.no_grad():
        for i, ch in ((0, 0), (5, 1), (11, 2), (17, 0), (23, 1)):
            d = torch.zeros_like(sc["colors"])
            d[i, ch] = h
            fd = (loss(sc["colors"] + d) - loss(sc["colors"] - d)) / (2 * h)
            assert g[i, ch].item() == pytest.approx(fd.item(), rel=1e-3, abs=1e-3)
    assert g.abs().max() > 0.1


# --------------------------------------------------------------------------------------------
# errors
# --------------------------------------------------------------------------------------------


def _bad_raster(**change):
    kw = dict(_render_scene(n=10), packed=False, with_ut=True)
    kw.update(change)
    return splatkit.rasterization(**kw)


@pytest.mark.parametrize("change, match", [
    (dict(with_eval3d=True, absgrad=True), r"^absgrad: the 3D-evaluated compositing gives means2d no gradient"),
    (dict(with_eval3d=True, camera_model="ortho"), r"^camera_model: with_eval3d supports 'pinhole', 'fisheye' and 'ftheta'"),
    (dict(camera_model="ftheta"), r"^ftheta_coeffs: the ftheta camera needs its FThetaCameraDistortionParameters"),
    (dict(camera_model="ftheta", with_ut=False), r"^camera_model: expected one of"),
    (dict(camera_model="ortho"), r"^camera_model: the UT projection supports \('pinhole', 'fisheye', 'ftheta'\)"),
    (dict(ftheta_coeffs=object()), r"^ftheta_coeffs: "),
    (dict(rolling_shutter=RollingShutterType.ROLLING_TOP_TO_BOTTOM), r"^viewmats_rs: a rolling shutter"),
    (dict(rolling_shutter="rolling"), r"^rolling_shutter: expected a RollingShutterType"),
    (dict(viewmats_rs=torch.eye(4).repeat(2, 1, 1)), r"^viewmats_rs: only for a rolling shutter"),
    (dict(rolling_shutter=RollingShutterType.ROLLING_TOP_TO_BOTTOM, viewmats_rs=torch.eye(4).repeat(1, 1, 1)),
     r"^viewmats_rs: expected shape \[2, 4, 4\]"),
    (dict(with_ut=False, rolling_shutter=RollingShutterType.ROLLING_TOP_TO_BOTTOM,
          viewmats_rs=torch.eye(4).repeat(2, 1, 1)), r"^rolling_shutter: a rolling shutter needs with_ut=True"),
    (dict(packed=True), r"^with_ut: not supported with packed=True"),
    (dict(sparse_grad=True), r"^with_ut: not supported with sparse_grad=True"),
    (dict(covars=torch.eye(3).repeat(10, 1, 1) * 0.01, quats=None, scales=None), r"^with_ut: needs quats and scales"),
    (dict(radial_coeffs=torch.zeros(2, 4)), r"^radial_coeffs: expected shape \[2, 6\]"),
    (dict(radial_coeffs=torch.zeros(2, 6), camera_model="fisheye"), r"^radial_coeffs: expected shape \[2, 4\]"),
    (dict(radial_coeffs=torch.zeros(1, 6)), r"^radial_coeffs: expected shape \[2, 6\]"),
    (dict(radial_coeffs=torch.zeros(2, 6, dtype=torch.float64)), r"^radial_coeffs: expected dtype torch.float32"),
    (dict(radial_coeffs=torch.full((2, 6), float("nan"))), r"^radial_coeffs: contains NaN"),
    # (the four are checked in one host read; the first non-finite one is named)
    (dict(radial_coeffs=torch.zeros(2, 6), tangential_coeffs=torch.tensor([[0.0, float("inf")], [0.0, 0.0]])),
     r"^tangential_coeffs: contains NaN"),
    (dict(thin_prism_coeffs=torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.0, float("nan"), 0.0, 0.0]])),
     r"^thin_prism_coeffs: contains NaN"),
    (dict(rolling_shutter=RollingShutterType.ROLLING_TOP_TO_BOTTOM,
          viewmats_rs=torch.eye(4).repeat(2, 1, 1).index_put_((torch.tensor([1]),), torch.full((4, 4), float("nan")))),
     r"^viewmats_rs: contains NaN"),
    (dict(tangential_coeffs=torch.zeros(2, 3)), r"^tangential_coeffs: expected shape \[2, 2\]"),
    (dict(thin_prism_coeffs=torch.zeros(2, 2)), r"^thin_prism_coeffs: expected shape \[2, 4\]"),
    (dict(tangential_coeffs=torch.zeros(2, 2), camera_model="fisheye"), r"^tangential_coeffs: not used by the fisheye"),
    (dict(thin_prism_coeffs=torch.zeros(2, 4), camera_model="fisheye"), r"^thin_prism_coeffs: not used by the fisheye"),
    (dict(with_ut=False, radial_coeffs=torch.zeros(2, 6)), r"^radial_coeffs: lens distortion needs with_ut=True"),
    (dict(with_ut=False, tangential_coeffs=torch.zeros(2, 2)), r"^tangential_coeffs: lens distortion needs with_ut"),
    (dict(with_ut=False, thin_prism_coeffs=torch.zeros(2, 4)), r"^thin_prism_coeffs: lens distortion needs with_ut"),
])
def test_rasterization_errors_name_the_argument(change, match):
    with pytest.raises(ValueError, match=match):
        _bad_raster(**change)


def test_projection_errors_name_the_argument():
    sc = _one((0.0, 0.0, 2.0))
    kw = dict(width=W, height=H)
    cases = [
        (dict(radial_coeffs=torch.zeros(1, 5)), r"^radial_coeffs: expected shape \[1, 6\]"),
        (dict(radial_coeffs=torch.zeros(1, 6), camera_model="fisheye"), r"^radial_coeffs: expected shape \[1, 4\]"),
        (dict(tangential_coeffs=torch.zeros(2)), r"^tangential_coeffs: expected shape \[1, 2\]"),
        (dict(thin_prism_coeffs=torch.zeros(1, 4, 1)), r"^thin_prism_coeffs: expected shape \[1, 4\]"),
        (dict(camera_model="ortho"), r"^camera_model: the UT projection supports"),
        (dict(camera_model="ftheta"), r"^ftheta_coeffs: the ftheta camera needs"),
        (dict(ftheta_coeffs=object()), r"^ftheta_coeffs: "),
        (dict(viewmats_rs=torch.eye(4)[None]), r"^viewmats_rs: "),
        (dict(rolling_shutter=RollingShutterType.ROLLING_LEFT_TO_RIGHT), r"^viewmats_rs: a rolling shutter"),
        (dict(ut_params=UnscentedTransformParameters(alpha=0.0)), r"^ut_params: expected alpha\^2 \(3 \+ kappa\) > 0"),
        (dict(ut_params=UnscentedTransformParameters(kappa=-3.0)), r"^ut_params: expected alpha"),
        (dict(ut_params=UnscentedTransformParameters(beta=float("nan"))), r"^ut_params.beta: expected a finite"),
        (dict(ut_params=object()), r"^ut_params: expected an UnscentedTransformParameters"),
        (dict(width=0), r"^width: expected an integer"),
        (dict(near_plane=1.0, far_plane=0.5), r"^far_plane: expected a value above near_plane"),
    ]
    for change, match in cases:
        with pytest.raises(ValueError, match=match):
            fully_fused_projection_with_ut(**{**sc, **kw, **change})
    with pytest.raises(ValueError, match=r"^quats: expected shape \[1, 4\]"):
        fully_fused_projection_with_ut(**{**sc, **kw, "quats": torch.zeros(2, 4)})
    with pytest.raises(ValueError, match=r"^means: contains NaN"):
        fully_fused_projection_with_ut(**{**sc, **kw, "means": torch.tensor([[float("nan"), 0.0, 2.0]])})
