"""Submanifold sparse 3D convolution in plain PyTorch (no spconv).

Outputs live on the input sites. A neighbour table lists, for every site, the row of the site at
each of the k^3 offsets (or a sentinel for an empty voxel); it is built from sorted voxel keys with
one `searchsorted` over all offsets. Its valid entries, grouped by offset, form a rulebook of
(output, input) pairs: the convolution gathers the inputs of all pairs once, multiplies each
offset's slice by its Cin x Cout weight and scatter-adds into the outputs. Point clouds are surfaces,
so only ~10-30 % of the k^3 neighbours exist; working on pairs skips the empty ones.

The backward is hand-written: the input gradient is the transposed convolution over the same
pairs (grad_out[i] @ W_k^T sent to input j), the weight gradient one matmul per offset; autograd
would keep the gathered [P, Cin] block alive between forward and backward.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from .point import Point

Rulebook = tuple[Tensor, Tensor, tuple[int, ...]]


def kernel_offsets(kernel_size: int, device: torch.device | None = None) -> Tensor:
    """[k^3, 3] int64 offsets in (-r..r)^3 with x slowest, z fastest (conv3d's kernel order)."""
    if kernel_size < 1 or kernel_size % 2 == 0:
        raise ValueError(f"kernel_size: expected an odd positive int, got {kernel_size}")
    r = kernel_size // 2
    axis = torch.arange(-r, r + 1, device=device)
    return torch.cartesian_prod(axis, axis, axis).reshape(-1, 3)


def neighbor_table(grid_coord: Tensor, batch: Tensor, kernel_size: int) -> Tensor:
    """Neighbour rows of each site for a submanifold conv.

    Args:
        grid_coord: [N, 3] int64 voxel coordinates (non-negative, unique per batch element).
        batch: [N] int64 batch index.
        kernel_size: odd k.
    Returns:
        [N, k^3] int64: row of the site at grid_coord + offset (same batch element), or N where that
        voxel is empty.
    """
    if grid_coord.dim() != 2 or grid_coord.shape[1] != 3:
        raise ValueError(f"grid_coord: expected shape [N, 3], got {list(grid_coord.shape)}")
    n = grid_coord.shape[0]
    offsets = kernel_offsets(kernel_size, grid_coord.device)
    r = kernel_size // 2
    g = grid_coord.long() + r  # shift so every queried coordinate is >= 0
    side = int(g.max().item()) + r + 1 if n else 1
    b = batch.long()

    def flat(c: Tensor, bb: Tensor) -> Tensor:
        return ((bb * side + c[..., 0]) * side + c[..., 1]) * side + c[..., 2]

    key = flat(g, b)
    sorted_key, perm = torch.sort(key)
    query = flat(g[:, None, :] + offsets[None], b[:, None])  # [N, k^3]
    pos = torch.searchsorted(sorted_key, query.reshape(-1)).clamp_max(max(n - 1, 0))
    found = sorted_key[pos] == query.reshape(-1)
    return torch.where(found, perm[pos], n).reshape(n, -1)


def rulebook(table: Tensor) -> Rulebook:
    """Valid (output row, input row) pairs of a neighbour table, grouped by kernel offset.

    Args:
        table: [N, k^3] int64 from `neighbor_table`.
    Returns:
        out_rows [P] int64, in_rows [P] int64 (pair p: output out_rows[p] reads input in_rows[p]),
        and the number of pairs of each offset, in offset order (their sum is P).
    """
    n = table.shape[0]
    valid = table.T < n  # [k^3, N]: nonzero() walks offsets first, so pairs come grouped by offset
    k_idx, out_rows = valid.nonzero(as_tuple=True)
    in_rows = table[out_rows, k_idx]
    counts = torch.bincount(k_idx, minlength=table.shape[1])
    return out_rows, in_rows, tuple(counts.tolist())


def _grouped_mm(rows: Tensor, weight: Tensor, counts: tuple[int, ...]) -> Tensor:
    """rows [P, Cin] whose groups (sizes `counts`) use weight[k] [Cin, Cout] -> [P, Cout]."""
    out = rows.new_empty(rows.shape[0], weight.shape[2])
    start = 0
    for k, c in enumerate(counts):
        if c:
            torch.mm(rows[start:start + c], weight[k], out=out[start:start + c])
        start += c
    return out


def _weight_grad(x_rows: Tensor, g_rows: Tensor, counts: tuple[int, ...], kk: int) -> Tensor:
    """dL/dW [k^3, Cin, Cout]: per offset, gathered inputs^T @ gathered output gradients."""
    grad = x_rows.new_zeros(kk, x_rows.shape[1], g_rows.shape[1])
    start = 0
    for k, c in enumerate(counts):
        if c:
            torch.mm(x_rows[start:start + c].T, g_rows[start:start + c], out=grad[k])
        start += c
    return grad


class _SubmanifoldConvFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, out_rows: Tensor, in_rows: Tensor,  # type: ignore[override]
                counts: tuple[int, ...]) -> Tensor:
        ctx.save_for_backward(x, weight, out_rows, in_rows)
        ctx.counts = counts
        y = _grouped_mm(x.index_select(0, in_rows), weight, counts)
        return x.new_zeros(x.shape[0], weight.shape[2]).index_add_(0, out_rows, y)

    @staticmethod
    def backward(ctx, grad_out: Tensor):  # type: ignore[override]
        x, weight, out_rows, in_rows = ctx.saved_tensors
        counts = ctx.counts
        g_rows = grad_out.contiguous().index_select(0, out_rows)
        grad_x = grad_w = None
        if ctx.needs_input_grad[0]:
            # Pair (i <- j, offset k) sends grad_out[i] @ W_k^T back to input j: the transposed conv.
            z = _grouped_mm(g_rows, weight.transpose(1, 2), counts)
            grad_x = x.new_zeros(x.shape).index_add_(0, in_rows, z)
        if ctx.needs_input_grad[1]:
            grad_w = _weight_grad(x.index_select(0, in_rows), g_rows, counts, weight.shape[0])
        return grad_x, grad_w, None, None, None


def submanifold_conv(x: Tensor, weight: Tensor, table: Tensor | Rulebook, bias: Tensor | None = None) -> Tensor:
    """Submanifold sparse conv on precomputed neighbours.

    out[i] = sum_k x[table[i, k]] @ weight[k] (+ bias), empty neighbours contributing nothing.

    Args:
        x: [N, Cin] features of N unique sites.
        weight: [k^3, Cin, Cout], offset order of `kernel_offsets` (the dense conv3d weight
            [Cout, Cin, k, k, k] equals weight.reshape(k, k, k, Cin, Cout).permute(4, 3, 0, 1, 2)).
        table: [N, k^3] int64 from `neighbor_table`, or its `rulebook` (cheaper to reuse).
        bias: [Cout] or None.
    Returns:
        [N, Cout].
    """
    if x.dim() != 2 or weight.dim() != 3 or weight.shape[1] != x.shape[1]:
        raise ValueError(f"x/weight: expected [N, Cin] and [k^3, Cin, Cout], got "
                         f"{list(x.shape)} and {list(weight.shape)}")
    if isinstance(table, Tensor):
        if table.shape != (x.shape[0], weight.shape[0]):
            raise ValueError(f"table: expected shape [{x.shape[0]}, {weight.shape[0]}], got {list(table.shape)}")
        table = rulebook(table)
    out_rows, in_rows, counts = table
    if len(counts) != weight.shape[0]:
        raise ValueError(f"table: rulebook has {len(counts)} offsets, weight has {weight.shape[0]}")
    # weight follows x's dtype so autocast-produced half features work (a no-op otherwise)
    out = _SubmanifoldConvFn.apply(x.contiguous(), weight.to(x.dtype), out_rows, in_rows, counts)
    return out if bias is None else out + bias


def cached_rulebook(point: Point, kernel_size: int) -> Rulebook:
    """The stage's rulebook for `kernel_size`, built once and shared through `point.cache`."""
    key = ("rulebook", kernel_size)
    if key not in point.cache:
        point.cache[key] = rulebook(neighbor_table(point.grid_coord, point.batch, kernel_size))
    return point.cache[key]


class SubMConv3d(nn.Module):
    """Submanifold sparse conv layer (spconv.SubMConv3d's role) on a `Point`'s voxel sites."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, bias: bool = True):
        super().__init__()
        kernel_offsets(kernel_size)  # validates
        self.in_channels, self.out_channels, self.kernel_size = in_channels, out_channels, kernel_size
        kk = kernel_size ** 3
        bound = 1.0 / math.sqrt(in_channels * kk)
        self.weight = nn.Parameter(torch.empty(kk, in_channels, out_channels).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(out_channels).uniform_(-bound, bound)) if bias else None

    def forward(self, feat: Tensor, point: Point) -> Tensor:
        """feat [N, Cin] on `point`'s sites -> [N, Cout]."""
        return submanifold_conv(feat, self.weight, cached_rulebook(point, self.kernel_size), self.bias)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}"
