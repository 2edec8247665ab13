"""splatkit.ply: the standard 3DGS PLY layout, exact round trips, and what Newton reads from it."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
import torch

from splatkit.ply import export_splats, load_ply

plyfile = pytest.importorskip("plyfile")


def _splats(N: int, K: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "means": torch.randn(N, 3, generator=g),
        "scales": torch.randn(N, 3, generator=g) - 3,
        "quats": torch.randn(N, 4, generator=g),
        "opacities": torch.randn(N, generator=g),
        "sh0": torch.randn(N, 1, 3, generator=g),
        "shN": torch.randn(N, K - 1, 3, generator=g),
    }


def _inria_names(num_rest_coeffs: int) -> list[str]:
    # the order of the reference code's construct_list_of_attributes
    names = ["x", "y", "z", "nx", "ny", "nz"]
    names += [f"f_dc_{i}" for i in range(3)]
    names += [f"f_rest_{i}" for i in range(num_rest_coeffs)]
    names += ["opacity"] + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)]
    return names


@pytest.mark.parametrize("K", [1, 4, 9, 16])
def test_round_trip_is_bitwise(tmp_path, K):
    p = _splats(37, K, seed=K)
    # values float32 text formatting would change: subnormals, extremes, negative zero
    p["means"][0] = torch.tensor([1e-45, -0.0, 3.4028235e38])
    p["opacities"][1] = 1.0000001
    path = tmp_path / "s.ply"
    data = export_splats(**p, save_to=str(path))
    assert path.read_bytes() == data
    q = load_ply(path)
    assert set(q) == set(p)
    for k in p:
        assert q[k].dtype == torch.float32 and q[k].shape == p[k].shape, k
        assert torch.equal(q[k].view(torch.int32), p[k].contiguous().view(torch.int32)), k


def test_header_is_the_inria_layout(tmp_path):
    data = export_splats(**_splats(5, 16))
    header, _, body = data.partition(b"end_header\n")
    lines = header.decode("ascii").strip().split("\n")
    assert lines[:3] == ["ply", "format binary_little_endian 1.0", "element vertex 5"]
    props = [ln.split() for ln in lines[3:]]
    assert all(p[:2] == ["property", "float"] for p in props)
    assert [p[2] for p in props] == _inria_names(45)
    assert len(body) == 5 * 62 * 4  # 62 float32 per Gaussian, nothing after
    # degree 0: no f_rest at all
    header0 = export_splats(**_splats(2, 1)).partition(b"end_header\n")[0].decode()
    assert [ln.split()[2] for ln in header0.strip().split("\n")[3:]] == _inria_names(0)


def test_two_gaussians_by_hand():
    # degree 1: shN [N, 3, 3] (basis, channel); Inria stores f_rest channel-major:
    # f_rest_0..2 = red of bases 1..3, f_rest_3..5 = green, f_rest_6..8 = blue
    means = torch.tensor([[1.0, 2.0, 3.0], [-0.5, 0.25, 8.0]])
    scales = torch.tensor([[math.log(0.1), math.log(0.2), math.log(0.3)], [0.0, -1.0, -2.0]])
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.5, -0.5, 0.5, 2.0]])
    opac = torch.tensor([0.0, -2.5])
    sh0 = torch.tensor([[[0.1, 0.2, 0.3]], [[-1.0, -2.0, -3.0]]])
    shN = torch.arange(18, dtype=torch.float32).reshape(2, 3, 3)  # shN[n, b, c] = 9n + 3b + c
    data = export_splats(means, scales, quats, opac, sh0, shN)
    body = data.partition(b"end_header\n")[2]
    rows = np.frombuffer(body, dtype="<f4").reshape(2, 26)
    for n in range(2):
        rest = [9 * n + 3 * b + c for c in range(3) for b in range(3)]
        expect = [*means[n].tolist(), 0.0, 0.0, 0.0, *sh0[n, 0].tolist(), *rest, opac[n].item(),
                  *scales[n].tolist(), *quats[n].tolist()]
        np.testing.assert_array_equal(rows[n], np.array(expect, dtype=np.float32))
    # first float of the body, by struct: x of Gaussian 0, little endian
    assert struct.unpack("<f", body[:4])[0] == 1.0


def test_non_finite_gaussians_are_dropped(tmp_path):
    p = _splats(6, 4)
    p["means"][1, 2] = float("nan")
    p["opacities"][3] = float("inf")
    p["shN"][5, 2, 1] = float("-inf")
    path = tmp_path / "f.ply"
    export_splats(**p, save_to=path)
    q = load_ply(path)
    keep = torch.tensor([0, 2, 4])
    for k in p:
        assert torch.equal(q[k], p[k][keep]), k


def test_reads_gsplat_layout_and_extra_properties(tmp_path):
    # gsplat's own writer omits the normals; other tools add properties. Found by name, in any order.
    N, R = 4, 3
    p = _splats(N, R + 1, seed=3)
    names = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", *(f"f_rest_{i}" for i in range(3 * R)), "opacity",
             "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3", "extra"]
    cols = torch.cat([p["means"], p["sh0"][:, 0], p["shN"].transpose(1, 2).reshape(N, -1), p["opacities"][:, None],
                      p["scales"], p["quats"], torch.ones(N, 1)], 1).numpy()
    order = list(reversed(range(len(names))))
    rec = np.empty(N, dtype=[(names[i], "<f4") for i in order])
    for i in order:
        rec[names[i]] = cols[:, i]
    path = tmp_path / "g.ply"
    plyfile.PlyData([plyfile.PlyElement.describe(rec, "vertex")]).write(str(path))
    q = load_ply(path)
    for k in p:
        assert torch.equal(q[k], p[k]), k
    # an ASCII file of float64 properties reads as well
    rec64 = np.empty(N, dtype=[(n, "f8") for n in names])
    for i, n in enumerate(names):
        rec64[n] = cols[:, i].astype(np.float64)
    plyfile.PlyData([plyfile.PlyElement.describe(rec64, "vertex")], text=True).write(str(tmp_path / "a.ply"))
    qa = load_ply(tmp_path / "a.ply")
    for k in p:
        torch.testing.assert_close(qa[k], p[k], rtol=1e-6, atol=1e-6)


def test_bad_inputs(tmp_path):
    p = _splats(3, 4)
    with pytest.raises(ValueError, match="format"):
        export_splats(**p, format="splat")
    with pytest.raises(ValueError, match="sh0"):
        export_splats(**{**p, "sh0": p["sh0"][:, 0]})
    with pytest.raises(ValueError, match="scales"):
        export_splats(**{**p, "scales": p["scales"][:2]})
    with pytest.raises(ValueError, match="shN"):
        export_splats(**{**p, "shN": torch.zeros(3, 2, 3)})
    with pytest.raises(ValueError, match="opacities"):
        export_splats(**{**p, "opacities": p["opacities"][:, None]})
    with pytest.raises(TypeError, match="means"):
        export_splats(**{**p, "means": p["means"].numpy()})
    with pytest.raises(TypeError, match="quats"):
        export_splats(**{**p, "quats": p["quats"].long()})
    # files that are not 3DGS PLYs
    rec = np.zeros(2, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    plyfile.PlyData([plyfile.PlyElement.describe(rec, "vertex")]).write(str(tmp_path / "pts.ply"))
    with pytest.raises(ValueError, match="lacks properties"):
        load_ply(tmp_path / "pts.ply")
    (tmp_path / "junk.ply").write_bytes(b"not a ply file\n")
    with pytest.raises(ValueError, match="not a valid PLY"):
        load_ply(tmp_path / "junk.ply")
    names = _inria_names(6)
    rec = np.zeros(1, dtype=[(n, "<f4") for n in names])  # 6 f_rest: K-1 = 2, not square - 1
    plyfile.PlyData([plyfile.PlyElement.describe(rec, "vertex")]).write(str(tmp_path / "k.ply"))
    with pytest.raises(ValueError, match="f_rest"):
        load_ply(tmp_path / "k.ply")


def test_device_and_dtype_of_inputs(tmp_path):
    p = _splats(4, 9)
    p64 = {k: v.double() for k, v in p.items()}
    assert export_splats(**p64) == export_splats(**p)
    q = load_ply_bytes(tmp_path, export_splats(**p))
    for k in p:
        assert torch.equal(q[k], p[k])


def load_ply_bytes(tmp_path, data: bytes):
    path = tmp_path / "b.ply"
    path.write_bytes(data)
    return load_ply(path)


# --------------------------------------------------------------------------------------------
# Newton (the simulator splatkit's scenes use) reads the file through newton.Gaussian.create_from_ply


def _newton_gaussian():
    newton = pytest.importorskip("newton")
    G = getattr(newton, "Gaussian", None)
    if G is None or not hasattr(G, "create_from_ply"):
        pytest.skip(f"newton {newton.__version__} has no Gaussian.create_from_ply")
    return G


def test_newton_reads_the_ply(tmp_path):
    G = _newton_gaussian()
    pytest.importorskip("open3d", reason="newton.Gaussian.create_from_ply reads PLY files through open3d>=0.20")
    p = _splats(50, 16, seed=7)
    path = tmp_path / "n.ply"
    export_splats(**p, save_to=path)
    g = G.create_from_ply(str(path))
    assert g.count == 50 and g.sh_degree == 3
    np.testing.assert_array_equal(g.positions, p["means"].numpy())
    # Newton keeps activated values: xyzw unit quaternions, linear scales, opacities in [0, 1]
    q = p["quats"].double()
    q = (q / q.norm(dim=-1, keepdim=True))[:, [1, 2, 3, 0]]
    np.testing.assert_allclose(g.rotations, q.numpy(), rtol=0, atol=1e-6)
    np.testing.assert_allclose(g.scales, p["scales"].double().exp().numpy(), rtol=1e-6)
    np.testing.assert_allclose(g.opacities, torch.sigmoid(p["opacities"].double()).numpy(), rtol=1e-6, atol=1e-7)
    # SH: 3 dc then the 45 rest in the file's channel-major order
    sh = torch.cat([p["sh0"][:, 0], p["shN"].transpose(1, 2).reshape(50, -1)], 1)
    np.testing.assert_array_equal(g.sh_coeffs, sh.numpy())


def test_newton_renders_the_ply_like_splatkit(tmp_path):
    """Splats written by export_splats, loaded by Newton and ray traced by its SensorCamera, cover the
    same pixels with the same colours as splatkit's rasterization of the same parameters (an
    elongated, rotated Gaussian catches a wxyz / xyzw or log / linear mix-up)."""
    G = _newton_gaussian()
    pytest.importorskip("open3d", reason="newton.Gaussian.create_from_ply reads PLY files through open3d>=0.20")
    newton = pytest.importorskip("newton")
    from splatkit import rasterization
    from splatkit.cameras import intrinsics_from_fovy, look_at
    from splatkit.scenes.render import SceneRenderer

    c, s = math.cos(math.pi / 8), math.sin(math.pi / 8)
    means = torch.tensor([[-0.3, 0.0, 0.0], [0.35, 0.0, 0.1]])
    scales = torch.log(torch.tensor([[0.25, 0.05, 0.05], [0.1, 0.1, 0.1]]))
    quats = torch.tensor([[c, 0.0, s, 0.0], [1.0, 0.0, 0.0, 0.0]])  # 45 deg about y: the long x axis -> (1, 0, -1)
    opacities = torch.full((2,), 6.0)
    rgb = torch.tensor([[0.9, 0.2, 0.1], [0.1, 0.8, 0.3]])
    sh0 = ((rgb - 0.5) / 0.28209479177387814)[:, None]
    shN = torch.zeros(2, 0, 3)
    path = tmp_path / "two.ply"
    export_splats(means, scales, quats, opacities, sh0, shN, save_to=path)
    builder = newton.ModelBuilder()
    builder.add_shape_gaussian(body=-1, gaussian=G.create_from_ply(str(path)))
    model = builder.finalize(device="cpu")
    W, H, fovy = 64, 48, math.radians(50)
    vm = look_at(torch.tensor([[0.0, -2.0, 0.0]]), torch.zeros(1, 3))
    ray = SceneRenderer(model, W, H, fovy, shadows=False).render(model.state(), vm).rgb[0].astype(np.float32) / 255
    K = intrinsics_from_fovy(fovy, W, H)[None]
    img, alpha, _ = rasterization(means, quats, scales.exp(), torch.sigmoid(opacities), rgb, vm, K, W, H)
    img, alpha = img[0].numpy(), alpha[0, ..., 0].numpy()
    hit_ray = ray.max(-1) > 0.05
    hit_ras = alpha > 0.5
    iou = (hit_ray & hit_ras).sum() / (hit_ray | hit_ras).sum()
    assert hit_ras.sum() > 40 and iou > 0.7, (hit_ras.sum(), hit_ray.sum(), iou)
    # the red Gaussian's long axis runs from the upper left to the lower right (image x = world x,
    # image down = world -z), at 45 degrees
    rows, cols = np.nonzero(hit_ray & (ray[..., 0] > ray[..., 1]))
    cov = np.cov(np.stack([cols, rows]).astype(np.float64))
    angle = math.degrees(0.5 * math.atan2(2 * cov[0, 1], cov[0, 0] - cov[1, 1]))
    assert abs(angle - 45.0) < 10.0 and cov[0, 0] + cov[1, 1] > 8.0, (angle, cov)
    core = hit_ray & hit_ras & (alpha > 0.9)
    assert np.abs(ray[core] - img[core]).mean() < 0.08
