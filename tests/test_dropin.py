"""The drop-in: ``splatkit.rasterization`` takes gsplat 1.5.3's arguments keyword for keyword, with
its defaults; values it cannot honour raise a ValueError naming the argument."""

from __future__ import annotations

import inspect

import pytest
import torch

import splatkit
from conftest import front_scene
from splatkit import RollingShutterType

# gsplat 1.5.3, gsplat/rendering.py: rasterization's parameters and defaults, in order
GSPLAT_RASTERIZATION = [
    ("means", None), ("quats", None), ("scales", None), ("opacities", None), ("colors", None), ("viewmats", None),
    ("Ks", None), ("width", None), ("height", None), ("near_plane", 0.01), ("far_plane", 1e10), ("radius_clip", 0.0),
    ("eps2d", 0.3), ("sh_degree", None), ("packed", True), ("tile_size", 16), ("backgrounds", None),
    ("render_mode", "RGB"), ("sparse_grad", False), ("absgrad", False), ("rasterize_mode", "classic"),
    ("channel_chunk", 32), ("distributed", False), ("camera_model", "pinhole"), ("segmented", False),
    ("covars", None), ("with_ut", False), ("with_eval3d", False), ("radial_coeffs", None),
    ("tangential_coeffs", None), ("thin_prism_coeffs", None), ("ftheta_coeffs", None),
    ("rolling_shutter", "GLOBAL"), ("viewmats_rs", None),
]


def test_signature_is_gsplats_keyword_for_keyword():
    params = list(inspect.signature(splatkit.rasterization).parameters.values())
    positional = [p for p in params if p.kind is p.POSITIONAL_OR_KEYWORD]
    assert [p.name for p in positional] == [n for n, _ in GSPLAT_RASTERIZATION]
    for p, (name, default) in zip(positional, GSPLAT_RASTERIZATION):
        if default is None and name in ("means", "quats", "scales", "opacities", "colors", "viewmats", "Ks", "width",
                                        "height"):
            assert p.default is p.empty, name
        elif name == "rolling_shutter":
            assert p.default is RollingShutterType.GLOBAL
        else:
            assert p.default == default, name
    assert [m.name for m in RollingShutterType] == ["ROLLING_TOP_TO_BOTTOM", "ROLLING_LEFT_TO_RIGHT",
                                                   "ROLLING_BOTTOM_TO_TOP", "ROLLING_RIGHT_TO_LEFT", "GLOBAL"]


def _scene():
    return front_scene(40)


def test_gsplats_defaults_passed_explicitly_change_nothing():
    sc = _scene()
    ref, ref_a, _ = splatkit.rasterization(**sc)
    explicit = {n: d for n, d in GSPLAT_RASTERIZATION[9:] if n != "rolling_shutter"}
    img, alpha, _ = splatkit.rasterization(**sc, **explicit, rolling_shutter=RollingShutterType.GLOBAL)
    assert torch.equal(img, ref) and torch.equal(alpha, ref_a)


@pytest.mark.parametrize("name,value", [
    ("radial_coeffs", torch.zeros(1, 6)), ("tangential_coeffs", torch.zeros(1, 2)),
    ("thin_prism_coeffs", torch.zeros(1, 4)), ("ftheta_coeffs", object()), ("viewmats_rs", torch.eye(4)[None]),
    ("rolling_shutter", RollingShutterType.ROLLING_TOP_TO_BOTTOM), ("with_ut", True), ("distributed", True),
    ("camera_model", "ftheta")])
def test_what_splatkit_cannot_honour_is_named(name, value):
    with pytest.raises(ValueError, match=f"^{name}"):
        splatkit.rasterization(**_scene(), **{name: value})
