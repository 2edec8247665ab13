"""Shared fixtures: seeded random scenes with awkward Gaussians, and device parametrisation."""

from __future__ import annotations

import math
import os

import pytest
import torch

from splatkit import cameras

os.environ.setdefault("SPLATKIT_CPU_THREADS", "2")
# torch on one thread: Warp's kernels already use both cores, and OpenMP teams spin-waiting on busy
# cores ran the small test problems 10-50x slower. The assertions hold for any thread count.
torch.set_num_threads(1)

CUDA = torch.cuda.is_available()
devices = ["cpu"] + (["cuda"] if CUDA else [])


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)) -> torch.Tensor:
    """OpenCV world-to-camera [4,4] (float64) for a camera at ``eye`` looking at ``target``."""
    return cameras.look_at(torch.tensor(eye, dtype=torch.float64), torch.tensor(target, dtype=torch.float64), up)


def random_scene(seed: int, n: int = 160, cameras: int = 2, channels: int = 3, width: int = 64, height: int = 48,
                 awkward: bool = True, per_camera_colors: bool = False):
    """A dict of float32 inputs for ``rasterization``.

    With ``awkward`` the scene also holds Gaussians behind the cameras, off-screen, tiny and huge.
    """
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g) * 2 - 1) * 0.8
    quats = torch.randn(n, 4, generator=g)
    scales = torch.exp(torch.rand(n, 3, generator=g) * 2.5 - 4.0)  # 0.018 .. 0.22
    opacities = torch.rand(n, generator=g) * 0.9 + 0.05
    viewmats, Ks = [], []
    for c in range(cameras):
        ang = 2 * math.pi * c / max(cameras, 1) + 0.3
        eye = (2.6 * math.cos(ang), 2.6 * math.sin(ang), 1.2 + 0.3 * c)
        viewmats.append(look_at(eye))
        f = 0.9 * width * (1 + 0.1 * c)
        Ks.append(torch.tensor([[f, 0, width / 2 + c], [0, f * 1.05, height / 2 - c], [0, 0, 1]], dtype=torch.float64))
    viewmats = torch.stack(viewmats)
    if awkward and n >= 8:
        cam0 = torch.linalg.inv(viewmats[0])
        behind = (cam0 @ torch.tensor([0.1, 0.0, -0.5, 1.0], dtype=torch.float64))[:3]
        means[0] = behind.float()  # behind camera 0
        means[1] = torch.tensor([40.0, -30.0, 5.0])  # far off-screen everywhere
        scales[2] = 1e-4  # tiny
        scales[3] = torch.tensor([0.9, 0.7, 0.8])  # huge: covers whole images
        opacities[3] = 0.3
        means[4] = (cam0 @ torch.tensor([0.0, 0.0, 0.005, 1.0], dtype=torch.float64))[:3].float()  # inside near plane
        opacities[5] = 0.002  # alpha-invisible
    shape = (cameras, n, channels) if per_camera_colors else (n, channels)
    colors = torch.rand(*shape, generator=g)
    return dict(means=means, quats=quats, scales=scales, opacities=opacities, colors=colors,
                viewmats=viewmats.float(), Ks=torch.stack(Ks).float(), width=width, height=height)


def front_scene(n: int) -> dict:
    """``n`` seeded Gaussians 3 m in front of one identity camera, 32x32: a minimal valid call."""
    g = torch.Generator().manual_seed(0)
    return dict(means=torch.randn(n, 3, generator=g) * 0.3 + torch.tensor([0.0, 0.0, 3.0]),
                quats=torch.randn(n, 4, generator=g), scales=torch.rand(n, 3, generator=g) * 0.1,
                opacities=torch.rand(n, generator=g), colors=torch.rand(n, 3, generator=g),
                viewmats=torch.eye(4)[None], Ks=torch.tensor([[[30.0, 0, 16], [0, 30.0, 16], [0, 0, 1]]]),
                width=32, height=32)


def eager_and_compiled(loss_of, sc: dict, names: tuple) -> tuple[list, list, int]:
    """``loss_of(*leaves)`` and its gradients in eager mode and under ``torch.compile``
    (aot_eager), leaves fresh copies of ``sc[name]``: ([(loss, grads)] x 2, the graph breaks'
    reasons, the number of graphs compiled)."""
    import torch._dynamo

    results = []
    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    for fn in (loss_of, torch.compile(loss_of, backend="aot_eager")):
        leaves = [sc[k].detach().clone().requires_grad_(True) for k in names]
        loss = fn(*leaves)
        loss.backward()
        results.append((loss.detach(), [x.grad for x in leaves]))
    return (results, list(torch._dynamo.utils.counters["graph_break"]),
            torch._dynamo.utils.counters["stats"]["unique_graphs"])


def to(scene: dict, device: str) -> dict:
    return {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in scene.items()}


@pytest.fixture(params=devices)
def device(request):
    return request.param


@pytest.fixture(scope="session")
def pretrain_dataset(tmp_path_factory):
    """A small simulated dataset (one bundled scene, 2 frames, 4 views at 48x36) shared by the
    pretraining and latent tests."""
    from splatkit.data import TabletopDataset
    from splatkit.scenes.dataset import build_dataset

    root = tmp_path_factory.mktemp("pretrain_data")
    build_dataset(root, scenes=["tabletop_a"], frames_per_scene=2, views=4, width=48, height=36, workers=1,
                  progress=False)
    return TabletopDataset(root, voxel_size=0.02)
