"""Point-cloud geometry: space-filling-curve codes, voxel downsampling, exact kNN and local geometry.

All functions take and return torch tensors on the caller's device. Index outputs are int64.
Batched clouds follow Pointcept: points of cloud ``b`` are contiguous, and ``offsets[b]`` is the
cumulative end index of cloud ``b`` (so ``offsets[-1] == N``).
"""

from __future__ import annotations

import operator
from typing import Literal, NamedTuple

import torch
from torch import Tensor

__all__ = [
    "CURVE_ORDERS",
    "curve_codes",
    "voxel_downsample",
    "offsets_to_batch",
    "batch_to_offsets",
    "knn",
    "MAX_K",
    "LocalGeometry",
    "local_geometry",
    "mean_neighbor_distance",
    "local_covariance",
    "pca_normals",
    "principal_frames",
]

MAX_K = 64

CURVE_ORDERS = ("z", "z-trans", "hilbert", "hilbert-trans")


# --------------------------------------------------------------------------------------------
# batching helpers


def _check_offsets(offsets: Tensor, n: int, name: str = "offsets") -> Tensor:
    if not isinstance(offsets, Tensor) or offsets.dim() != 1 or offsets.numel() == 0:
        raise ValueError(f"{name} must be a non-empty 1-D tensor of cumulative end indices")
    if offsets.dtype.is_floating_point or offsets.dtype == torch.bool:
        raise ValueError(f"{name} must be an integer tensor, got {offsets.dtype}")
    off = offsets.long()
    counts = torch.diff(off, prepend=off.new_zeros(1))
    # one host read for both checks
    bad = torch.stack([(counts < 0).any(), off[-1] != n]).cpu()
    if bool(bad[0]):
        raise ValueError(f"{name} must be non-decreasing cumulative end indices, got {offsets.tolist()}")
    if bool(bad[1]):
        raise ValueError(f"{name}[-1] must equal the number of points ({n}), got {int(off[-1])}")
    return off


def offsets_to_batch(offsets: Tensor, n: int | None = None) -> Tensor:
    """Batch index per point from cumulative end offsets.

    Args:
        offsets: [B] int, cumulative end indices (Pointcept style).
        n: number of points; defaults to ``offsets[-1]``.

    Returns:
        [N] int64 batch index of every point.
    """
    n = int(offsets[-1]) if n is None else n
    return _batch_from_offsets(_check_offsets(offsets, n), n)


def _batch_from_offsets(off: Tensor, n: int) -> Tensor:
    counts = torch.diff(off, prepend=off.new_zeros(1))
    return torch.repeat_interleave(torch.arange(off.numel(), device=off.device), counts, output_size=n)


def batch_to_offsets(batch: Tensor, num_batches: int | None = None) -> Tensor:
    """Cumulative end offsets [B] int64 from a sorted per-point batch index [N]."""
    if num_batches is None:
        num_batches = int(batch.max()) + 1 if batch.numel() else 0
    return torch.cumsum(torch.bincount(batch.long(), minlength=num_batches), 0)


# --------------------------------------------------------------------------------------------
# space-filling curves (PTv3 serialization)


def _spread_bits3(v: Tensor) -> Tensor:
    """Insert two zero bits between each of the low 21 bits of ``v`` (bit i -> bit 3i)."""
    v = v & 0x1FFFFF
    v = (v | (v << 32)) & 0x1F00000000FFFF
    v = (v | (v << 16)) & 0x1F0000FF0000FF
    v = (v | (v << 8)) & 0x100F00F00F00F00F
    v = (v | (v << 4)) & 0x10C30C30C30C30C3
    v = (v | (v << 2)) & 0x1249249249249249
    return v


def _morton3(c0: Tensor, c1: Tensor, c2: Tensor) -> Tensor:
    # Pointcept / OCNN convention: within each 3-bit group the first coordinate is the most
    # significant bit (bit 3i+2), the last the least significant (bit 3i).
    return (_spread_bits3(c0) << 2) | (_spread_bits3(c1) << 1) | _spread_bits3(c2)


def _hilbert3(c0: Tensor, c1: Tensor, c2: Tensor, depth: int) -> Tensor:
    """Hilbert index by Skilling's transform (AIP Conf. Proc. 707, 2004), vectorised over points.

    The bit layout matches Pointcept's ``hilbert.encode`` (numpy-hilbert-curve): the transposed
    index is interleaved with the first coordinate most significant, then Gray-decoded as one
    3*depth-bit string.
    """
    x = [c0.clone(), c1.clone(), c2.clone()]
    q = 1 << (depth - 1)
    while q > 1:
        p = q - 1
        for i in range(3):
            on = (x[i] & q) != 0
            if i == 0:
                x[0] = torch.where(on, x[0] ^ p, x[0])
            else:
                t = (x[0] ^ x[i]) & p
                x0 = torch.where(on, x[0] ^ p, x[0] ^ t)
                x[i] = torch.where(on, x[i], x[i] ^ t)
                x[0] = x0
        q >>= 1
    h = _morton3(x[0], x[1], x[2])
    # Gray -> binary over the whole interleaved string: prefix xor from the top bit down
    shift = 1
    while shift < 3 * depth:
        h = h ^ (h >> shift)
        shift <<= 1
    return h


def curve_codes(
    grid_coord: Tensor,
    order: str,
    depth: int = 16,
    batch: Tensor | None = None,
) -> Tensor:
    """Space-filling-curve code of integer grid coordinates, as Pointcept's ``serialization.encode``.

    Args:
        grid_coord: [N, 3] int64 non-negative voxel coordinates, each below ``2**depth``.
        order: one of ``"z"`` (Morton), ``"z-trans"``, ``"hilbert"``, ``"hilbert-trans"``. The
            ``-trans`` variants encode the coordinates with the first two axes swapped
            (``grid_coord[:, [1, 0, 2]]``), exactly as Pointcept does.
        depth: bits per axis, 1..21.
        batch: optional [N] int64 batch index, placed above the code: ``batch << (3*depth) | code``.

    Returns:
        [N] int64 codes; sorting them groups points by batch, then along the curve.
        Morton bit layout: bit ``3i+2`` is bit ``i`` of the first coordinate, ``3i+1`` of the
        second, ``3i`` of the third.
    """
    if order not in CURVE_ORDERS:
        raise ValueError(f"order must be one of {CURVE_ORDERS}, got {order!r}")
    if not isinstance(depth, int) or not 1 <= depth <= 21:
        raise ValueError(f"depth must be an int in [1, 21], got {depth!r}")
    if not isinstance(grid_coord, Tensor) or grid_coord.dim() != 2 or grid_coord.shape[1] != 3:
        raise ValueError(f"grid_coord must be an [N, 3] integer tensor, got {getattr(grid_coord, 'shape', grid_coord)}")
    if grid_coord.dtype.is_floating_point or grid_coord.dtype == torch.bool:
        raise ValueError(f"grid_coord must be an integer tensor, got {grid_coord.dtype}")
    g = grid_coord.long()
    checks = [g.min() < 0, g.max() >= (1 << depth)] if g.numel() else []
    if batch is not None:
        if not isinstance(batch, Tensor) or batch.shape != (g.shape[0],) or batch.dtype.is_floating_point:
            raise ValueError(f"batch must be an [N] integer tensor with N={g.shape[0]}")
        batch = batch.long()
        if batch.numel():
            checks += [batch.min() < 0, batch.max() >= (1 << (63 - 3 * depth))]
    if checks:
        flags = torch.stack(checks).cpu().tolist()
        if flags[0] or flags[1]:
            raise ValueError(f"grid_coord values must lie in [0, 2**{depth}) for depth={depth}")
        if len(flags) > 2 and (flags[2] or flags[3]):
            raise ValueError(f"batch values must lie in [0, 2**{63 - 3 * depth}) for depth={depth}")

    c0, c1, c2 = g[:, 0], g[:, 1], g[:, 2]
    if order.endswith("-trans"):
        c0, c1 = c1, c0
    if order.startswith("z"):
        code = _morton3(c0, c1, c2)
    else:
        code = _hilbert3(c0, c1, c2, depth)
    if batch is not None:
        code = (batch << (3 * depth)) | code
    return code


# --------------------------------------------------------------------------------------------
# voxel downsampling

_REDUCES = ("mean", "max", "first")


def voxel_downsample(
    points: Tensor,
    voxel_size: float,
    features: Tensor | None = None,
    reduce: str = "mean",
    offsets: Tensor | None = None,
    *,
    return_offsets: bool = False,
) -> tuple[Tensor, Tensor | None, Tensor] | tuple[Tensor, Tensor | None, Tensor, Tensor]:
    """Voxel-grid downsampling with an inverse map.

    A point ``p`` falls in voxel ``floor(p / voxel_size)``; voxels of different clouds never merge.

    Args:
        points: [N, 3] float coordinates (world units).
        voxel_size: voxel edge length, same units, > 0.
        features: optional [N, F] per-point features.
        reduce: how ``features`` are reduced per voxel: ``"mean"``, ``"max"`` (per channel), or
            ``"first"`` (the feature of the lowest-index point of the voxel). Output points are
            always the mean of the voxel's points, whatever ``reduce`` is.
        offsets: optional [B] int cumulative end indices of batched clouds (points sorted by cloud).
        return_offsets: also return the [B] int64 cumulative end offsets of the output voxels.

    Returns:
        ``(voxel_points [M, 3], voxel_features [M, F] or None, inverse [N] int64)`` and, with
        ``return_offsets``, ``voxel_offsets [B]``. Voxels are ordered by (cloud, x, y, z) voxel
        index, so each output cloud is contiguous; ``inverse[i]`` is the voxel of point ``i``.
        Gradients flow to ``points`` and to ``features`` (mean/max/first) through torch ops.
    """
    if not isinstance(points, Tensor) or points.dim() != 2 or points.shape[1] != 3 or not points.is_floating_point():
        raise ValueError(f"points must be an [N, 3] float tensor, got {getattr(points, 'shape', points)}")
    if not (float(voxel_size) > 0.0):
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    if reduce not in _REDUCES:
        raise ValueError(f"reduce must be one of {_REDUCES}, got {reduce!r}")
    n = points.shape[0]
    if features is not None:
        if not isinstance(features, Tensor) or features.dim() != 2 or features.shape[0] != n:
            raise ValueError(f"features must be an [N, F] tensor with N={n}, got {getattr(features, 'shape', features)}")
        if features.device != points.device:
            raise ValueError("features must be on the same device as points")
        if reduce == "mean" and not features.is_floating_point():
            raise ValueError("reduce='mean' needs floating-point features")
    dev = points.device
    if offsets is not None:
        offsets = _check_offsets(torch.as_tensor(offsets, device=dev), n)
        batch = _batch_from_offsets(offsets, n)
        nb = offsets.numel()
    else:
        batch = torch.zeros(n, dtype=torch.long, device=dev)
        nb = 1
    if n == 0:
        empty_f = None if features is None else features[:0]
        out = (points[:0], empty_f, torch.zeros(0, dtype=torch.long, device=dev))
        return (*out, torch.zeros(nb, dtype=torch.long, device=dev)) if return_offsets else out

    if not bool(torch.isfinite(points).all()):
        raise ValueError("points must be finite")
    cells = torch.floor(points.detach().double() / float(voxel_size))
    # range-check in float64 first: .long() of a value beyond int64 is undefined (merges voxels)
    lo, hi = torch.stack([cells.min(0).values, cells.max(0).values]).cpu().tolist()
    if not all(-(2.0**62) < c < 2.0**62 for c in lo + hi):
        big = max(abs(c) for c in lo + hi)
        raise ValueError(
            f"voxel_size {voxel_size} too small for these points: voxel indices |points / voxel_size| "
            f"reach {big:.3g}, beyond int64 keys (2**62); increase voxel_size"
        )
    ext = [int(h) - int(l) + 1 for l, h in zip(lo, hi)]
    if nb * ext[0] * ext[1] * ext[2] >= 2**62:
        raise ValueError("voxel grid too fine for int64 keys: increase voxel_size")
    grid = cells.long() - torch.tensor([int(l) for l in lo], dtype=torch.long, device=dev)
    key = ((batch * ext[0] + grid[:, 0]) * ext[1] + grid[:, 1]) * ext[2] + grid[:, 2]
    uniq, inverse, counts = torch.unique(key, sorted=True, return_inverse=True, return_counts=True)
    m = counts.numel()

    vox_pts = torch.zeros(m, 3, dtype=points.dtype, device=dev).index_add_(0, inverse, points)
    vox_pts = vox_pts / counts.to(points.dtype).unsqueeze(1)

    vox_feat = None
    if features is not None:
        f = features.shape[1]
        if reduce == "mean":
            vox_feat = torch.zeros(m, f, dtype=features.dtype, device=dev).index_add_(0, inverse, features)
            vox_feat = vox_feat / counts.to(features.dtype).unsqueeze(1)
        elif reduce == "max":
            vox_feat = features.new_zeros(m, f).scatter_reduce(
                0, inverse.unsqueeze(1).expand(n, f), features, reduce="amax", include_self=False
            )
        else:
            first = torch.full((m,), n, dtype=torch.long, device=dev).scatter_reduce_(
                0, inverse, torch.arange(n, device=dev), reduce="amin"
            )
            vox_feat = features[first]

    if not return_offsets:
        return vox_pts, vox_feat, inverse
    vox_offsets = batch_to_offsets(uniq // (ext[0] * ext[1] * ext[2]), nb)  # the cloud is the key's top part
    return vox_pts, vox_feat, inverse, vox_offsets


# --------------------------------------------------------------------------------------------
# exact kNN


def _check_int(v, name: str, lo: int, hi: int) -> int:
    try:
        iv = operator.index(v)
    except TypeError:
        iv = None
    if iv is None or isinstance(v, bool) or not lo <= iv <= hi:
        raise ValueError(f"{name} must be an int in [{lo}, {hi}], got {v!r}")
    return iv


def _check_xyz(t, name: str) -> Tensor:
    if not isinstance(t, Tensor) or t.dim() != 2 or t.shape[1] != 3 or not t.is_floating_point():
        raise ValueError(f"{name} must be an [N, 3] float tensor, got {getattr(t, 'shape', type(t).__name__)}")
    return t


@torch.no_grad()
def knn(
    points: Tensor,
    k: int,
    queries: Tensor | None = None,
    offsets: Tensor | None = None,
    query_offsets: Tensor | None = None,
    algorithm: Literal["auto", "grid", "brute"] = "auto",
) -> tuple[Tensor, Tensor]:
    """Exact k nearest neighbours (Euclidean) on a Warp hash grid or by brute force, CPU or CUDA.

    Args:
        points: [N, 3] float coordinates (computed in float32).
        k: neighbours per query, 1..64.
        queries: [Q, 3] float query positions; ``None`` queries every point itself, in which case
            each point finds itself at distance 0 (in column 0 unless exact duplicates with a
            lower index exist: ties are broken by lower index).
        offsets: [B] int cumulative end indices of batched clouds (points sorted by cloud).
            Neighbours of a query come only from its own cloud.
        query_offsets: [B] int cumulative end indices of the queries per cloud (queries sorted by
            cloud); required when both ``queries`` and ``offsets`` are given. With ``queries=None``
            it is ignored (the queries are the points, batched by ``offsets``).
        algorithm: ``"grid"`` searches a Warp hash grid; ``"brute"`` scans every point of the
            query's cloud (one Warp thread per query); ``"auto"`` scans when the candidate pairs
            (points x queries, per cloud) are few enough that the grid's setup would cost more
            (``splatkit.knn_search.BRUTE_FORCE_PAIRS``, per device type), else uses the grid.
            All three return the same rows, bit for bit.

    Returns:
        ``(sqdist, idx)``: sqdist [Q, k] float32 squared distances in ascending order, idx [Q, k]
        int64 indices into ``points`` (global, not per cloud). Ties are ordered by lower index.
        When a query's cloud has fewer than k points, the missing columns hold sqdist ``inf``
        and idx ``-1``. No gradient flows (recompute distances from ``idx`` for one).

    The result is exact for any input (duplicates, planes, lines, outliers, tiny clouds). Exact
    duplicates, when many, are searched once per position: they cost no more than distinct points.
    Raises ValueError naming ``points`` (or ``queries``) when squared distances within a cloud
    (its bounding-box diagonal, with its queries, squared) would overflow float32, i.e. beyond
    about 1.8e19 units. On the CPU the search runs on ``SPLATKIT_CPU_THREADS`` threads (default:
    the available cores, at most 8).
    """
    from splatkit.knn_search import knn_search

    _check_xyz(points, "points")
    k = _check_int(k, "k", 1, MAX_K)
    if algorithm not in ("auto", "grid", "brute"):
        raise ValueError(f"algorithm must be 'auto', 'grid' or 'brute', got {algorithm!r}")
    self_query = queries is None
    if not self_query:
        _check_xyz(queries, "queries")
        if queries.device != points.device:
            raise ValueError(f"queries must be on the points' device {points.device}, got {queries.device}")
    n = points.shape[0]
    pts = points.detach().to(torch.float32).contiguous()
    qs = pts if self_query else queries.detach().to(torch.float32).contiguous()
    pb = qb = None
    nb = 1
    if offsets is not None:
        off = _check_offsets(torch.as_tensor(offsets, device=points.device), n)
        nb = off.numel()
        pb = _batch_from_offsets(off, n)
        if self_query:
            qb = pb
        else:
            if query_offsets is None:
                raise ValueError("query_offsets is required when queries and offsets are both given")
            qoff = _check_offsets(torch.as_tensor(query_offsets, device=points.device), qs.shape[0], "query_offsets")
            if qoff.numel() != nb:
                raise ValueError(f"query_offsets must have one entry per cloud ({nb}), got {qoff.numel()}")
            qb = _batch_from_offsets(qoff, qs.shape[0])
    elif query_offsets is not None:
        raise ValueError("query_offsets needs offsets")
    return knn_search(pts, qs, k, pb, qb, nb, self_query, algorithm)


# --------------------------------------------------------------------------------------------
# local geometry from kNN neighbourhoods


class LocalGeometry(NamedTuple):
    """Per-point geometry of the k-nearest-neighbour neighbourhood (self included).

    Attributes:
        centroid: [N, 3] mean of the neighbourhood.
        covariance: [N, 3, 3] covariance of the neighbourhood about its mean (divided by count).
        eigenvalues: [N, 3] covariance eigenvalues, descending (lambda_major >= lambda_mid >= lambda_minor).
        frames: [N, 4] wxyz unit quaternions (w >= 0) of the rotation whose columns are the major
            axis, ``normal x major`` and the normal: a Gaussian with this rotation has its third
            scale along the surface normal.
        normals: [N, 3] unit normals (minor eigenvector). Oriented towards ``viewpoint`` when one
            is given, else with their largest-magnitude component positive.
        spacing: [N] root mean squared distance to the ``spacing_k`` nearest other points (the
            3DGS initial scale); 0 for a point alone in its cloud.
        knn_sqdist: [N, k] float32 and ``knn_idx`` [N, k] int64: the kNN table used.
    """

    centroid: Tensor
    covariance: Tensor
    eigenvalues: Tensor
    frames: Tensor
    normals: Tensor
    spacing: Tensor
    knn_sqdist: Tensor
    knn_idx: Tensor


@torch.no_grad()
def local_geometry(
    points: Tensor,
    k: int = 16,
    offsets: Tensor | None = None,
    spacing_k: int = 3,
    viewpoint: Tensor | tuple[float, float, float] | None = None,
) -> LocalGeometry:
    """kNN-local geometry of a point cloud: covariance, PCA normals and frames, spacing.

    Args:
        points: [N, 3] float coordinates.
        k: neighbourhood size including the point itself, 2..64 (and > ``spacing_k``).
        offsets: optional [B] cumulative end indices of batched clouds.
        spacing_k: how many nearest other points the spacing averages over (3DGS uses 3).
        viewpoint: optional [3] position that the normals should face.

    Returns:
        :class:`LocalGeometry`, float32 tensors on the points' device (no gradient).
    """
    import warp as wp

    from splatkit._warp import launch, launch_scope
    from splatkit.kernels.geometry import local_pca

    _check_xyz(points, "points")
    k = _check_int(k, "k", 2, MAX_K)
    spacing_k = _check_int(spacing_k, "spacing_k", 1, k - 1)
    dev = points.device
    n = points.shape[0]
    vp = (0.0, 0.0, 0.0)
    if viewpoint is not None:
        vpt = torch.as_tensor(viewpoint, dtype=torch.float32).flatten().cpu()
        if vpt.numel() != 3:
            raise ValueError(f"viewpoint must have 3 coordinates, got {vpt.numel()}")
        vp = tuple(float(v) for v in vpt)
    pts = points.detach().to(torch.float32).contiguous()
    sqd, idx = knn(pts, k, offsets=offsets)
    centroid = torch.empty(n, 3, dtype=torch.float32, device=dev)
    cov = torch.empty(n, 3, 3, dtype=torch.float32, device=dev)
    evals = torch.empty(n, 3, dtype=torch.float32, device=dev)
    frames = torch.empty(n, 4, dtype=torch.float32, device=dev)
    normals = torch.empty(n, 3, dtype=torch.float32, device=dev)
    if n:

        with launch_scope(pts) as wpdev:
            launch(
                local_pca,
                dim=n,
                inputs=[pts, idx, wp.vec3(*vp), int(viewpoint is not None)],
                outputs=[centroid, cov, evals, frames, normals],
                device=wpdev,
            )
    return LocalGeometry(centroid, cov, evals, frames, normals, _spacing(sqd, idx, spacing_k), sqd, idx)


def _spacing(sqd: Tensor, idx: Tensor, m: int) -> Tensor:
    """Root mean squared distance to the m nearest other points of a self-kNN table (column 0 is
    the point itself, or an exact duplicate: distance 0 either way); 0 where there are none."""
    d, valid = sqd[:, 1 : m + 1], idx[:, 1 : m + 1] >= 0
    cnt = valid.sum(1)
    return (torch.where(valid, d, torch.zeros_like(d)).sum(1) / cnt.clamp_min(1)).sqrt()


@torch.no_grad()
def mean_neighbor_distance(points: Tensor, k: int = 3, offsets: Tensor | None = None) -> Tensor:
    """3DGS-style initial scale: root mean squared distance to the k nearest other points.

    Args:
        points: [N, 3] float coordinates.
        k: number of other points averaged (3DGS uses 3), 1..63.
        offsets: optional [B] cumulative end indices of batched clouds.

    Returns:
        [N] float32 distances (same units as points); 0 for a point alone in its cloud, and the
        average over the available points in clouds with at most k points.
    """
    k = _check_int(k, "k", 1, MAX_K - 1)
    sqd, idx = knn(points, k + 1, offsets=offsets)
    return _spacing(sqd, idx, k)


def local_covariance(points: Tensor, k: int = 16, offsets: Tensor | None = None) -> Tensor:
    """[N, 3, 3] covariance of each point's k-nearest-neighbour neighbourhood (self included)."""
    return local_geometry(points, k, offsets).covariance


def pca_normals(
    points: Tensor,
    k: int = 16,
    offsets: Tensor | None = None,
    viewpoint: Tensor | tuple[float, float, float] | None = None,
) -> Tensor:
    """[N, 3] unit PCA normals (minor eigenvector of the kNN covariance); see :func:`local_geometry`."""
    return local_geometry(points, k, offsets, viewpoint=viewpoint).normals


def principal_frames(points: Tensor, k: int = 16, offsets: Tensor | None = None) -> Tensor:
    """[N, 4] wxyz quaternions of the PCA frames (major, middle, normal); see :func:`local_geometry`."""
    return local_geometry(points, k, offsets).frames
