"""Pure-torch stand-in for the two nerfacc functions gsplat's PyTorch references call
(``render_weight_from_alpha``, ``accumulate_along_rays``), in float64; samples come grouped by ray."""
import torch


def render_weight_from_alpha(alphas, ray_indices=None, n_rays=None, packed_info=None):
    a = alphas.double()
    log_t = torch.log1p(-a)
    csum = torch.cumsum(log_t, 0)
    excl = csum - log_t  # inclusive minus own term
    # subtract the cumulative sum before each ray's first sample
    first = torch.ones_like(ray_indices, dtype=torch.bool)
    first[1:] = ray_indices[1:] != ray_indices[:-1]
    start_idx = torch.cummax(torch.where(first, torch.arange(len(a), device=a.device), torch.zeros_like(ray_indices)), 0)[0]
    base = (csum - log_t)[start_idx]
    trans = torch.exp(excl - base)
    weights = a * trans
    return weights.to(alphas.dtype), trans.to(alphas.dtype)


def accumulate_along_rays(weights, values=None, ray_indices=None, n_rays=None):
    src = weights[:, None] if values is None else weights[:, None] * values
    out = torch.zeros((n_rays, src.shape[-1]), dtype=src.dtype, device=src.device)
    return out.index_add(0, ray_indices, src)
