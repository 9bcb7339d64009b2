"""ASpanFormer's attention pieces: channel layer norm, full softmax attention and the global-local
(hierarchical) attention whose local levels sample keys around a predicted flow with an adaptive span.

Tensors are channel-first, ``[N, C, H, W]`` grids or ``[N, C, L]`` sequences; heads are contiguous channel
chunks (channel c belongs to head c // (C / heads)).
"""
import torch
import torch.nn as nn
import torch.nn.functional as F

MASKED_LOGIT = -1e8


class LayerNorm2d(nn.Module):
    """Per-pixel normalisation over channels with the unbiased std; eps is added to the std, as released."""

    def __init__(self, dim, eps=1e-6):
        super().__init__()
        self.affine = nn.Parameter(torch.ones(dim))
        self.bias = nn.Parameter(torch.zeros(dim))
        self.eps = eps

    def forward(self, x):
        """x: [N, C, H, W] -> [N, C, H, W] float32.

        Computed in float32 whatever the input: autocast leaves mean/std in the input's dtype, and a bfloat16
        std here moves enough coarse matches in fast mode to cost ~4 % of them (outdoor config).
        """
        x = x.float()
        mean = x.mean(1, keepdim=True)
        std = x.std(1, keepdim=True)
        return self.affine[:, None, None] * (x - mean) / (std + self.eps) + self.bias[:, None, None]


def full_attention(q, k, v, num_heads, q_mask=None, kv_mask=None, temperature=1.0):
    """Softmax attention over all keys.

    q: [N, C, L], k: [N, C, S], v: [N, C, S]; masks [N, L] / [N, S] (True = valid; masked logits -1e8).
    temperature: scalar (tensor or float) multiplying the 1/sqrt(head dim) logit scale. Returns [N, C, L].
    """
    n, channels, length = q.shape
    head_dim = channels // num_heads
    q = q.reshape(n, num_heads, head_dim, length)
    k = k.reshape(n, num_heads, head_dim, -1)
    v = v.reshape(n, num_heads, head_dim, -1)
    # the scale goes on the queries: one [N, C, L] product instead of one per logit
    logits = (q * (temperature / head_dim ** 0.5)).transpose(2, 3) @ k
    if q_mask is not None:
        valid = q_mask[:, None, :, None] & kv_mask[:, None, None, :]
        logits = logits.masked_fill(~valid, MASKED_LOGIT)
    weights = torch.softmax(logits, -1)
    return (v @ weights.transpose(2, 3)).reshape(n, channels, length)


def sample_offsets(samples_per_axis):
    """[R², 2] (x, y) offsets of an R x R sampling grid centred on 0, row-major over (x, y)."""
    steps = torch.arange(samples_per_axis, dtype=torch.float32) - (samples_per_axis - 1) / 2
    return torch.stack(torch.meshgrid(steps, steps, indexing="ij"), -1).reshape(-1, 2)


def min_pool(mask, size):
    """[N, H, W] bool -> [N, H/s0, W/s1]: a pooled cell is valid only if all its cells are."""
    return -F.max_pool2d(-mask[:, None].float(), size, size)[:, 0] > 0.5


def bilinear_heads(table, grid):
    """Per-head ``F.grid_sample(..., "bilinear", "zeros", align_corners=False)`` of channel rows.

    table: [N, H, W, heads, F] (per cell and head, F features); grid: [N, G, S, 2] normalised (x, y) in
    [-1, 1]. Returns [N, heads, G, S, F], the layout the per-head products read without a copy.
    The four corners are gathered and weighted by one ``embedding_bag``: several times faster on CPU than
    grid_sample, whose kernel walks the channels of every sample one by one. Same arithmetic up to the
    order of the four-term sums; differentiable in table and grid.
    """
    n, height, width, heads, features = table.shape
    size = grid.new_tensor([width, height])
    pixel = ((grid + 1) * size - 1) / 2
    corner = pixel.floor()
    frac = pixel - corner
    corner = corner.long()
    x0, y0, fx, fy = corner[..., 0], corner[..., 1], frac[..., 0], frac[..., 1]
    xs = torch.stack([x0, x0 + 1, x0, x0 + 1], -1)
    ys = torch.stack([y0, y0, y0 + 1, y0 + 1], -1)
    weights = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], -1)
    inside = (xs >= 0) & (xs < width) & (ys >= 0) & (ys < height)
    batch = torch.arange(n, device=grid.device).view(n, 1, 1, 1) * (height * width)
    cell = torch.where(inside, batch + ys * width + xs, 0)
    # bags ordered (n, head, group, sample): row (cell, head) of the table
    index = cell[:, None] * heads + torch.arange(heads, device=grid.device).view(1, heads, 1, 1, 1)
    weights = torch.where(inside, weights, 0).to(table.dtype)[:, None].expand(index.shape)
    # contiguous rows: the embedding_bag kernel is ~10x slower on strided ones
    rows = table.reshape(-1, features).contiguous()
    sampled = F.embedding_bag(index.reshape(-1, 4), rows, per_sample_weights=weights.reshape(-1, 4), mode="sum")
    return sampled.reshape(n, heads, *grid.shape[1:-1], features)


class HierachicalAttention(nn.Module):
    """Three-level attention of image A's queries over image B (name as in the released state dict).

    Level 0: full attention between the grids average-pooled by ``ds`` (learnable temperature ``temp``).
    Levels 1 (1/16) and 2 (1/8): queries in 2 x 2 groups attend to R x R keys sampled bilinearly around
    the group's mean flow target, spaced by the group's mean span. Messages are upsampled (nearest) to
    the query grid and fused by ``merge_head``.
    """

    def __init__(self, d_model, num_heads, group_size, samples_per_axis, radius_scale):
        super().__init__()
        self.d_model = d_model
        self.num_heads = num_heads
        self.group_size = group_size
        self.samples_per_axis = samples_per_axis
        self.radius_scale = radius_scale
        self.merge_head = nn.Sequential(
            nn.Conv1d(3 * d_model, d_model, 1, bias=False), nn.ReLU(inplace=True),
            nn.Conv1d(d_model, d_model, 1, bias=False))
        self.temp = nn.Parameter(torch.tensor(1.0))
        # a constant; the released checkpoints store it as a frozen parameter
        self.register_buffer("sample_offset", sample_offsets(samples_per_axis))

    def forward(self, query, key, value, flow, size_q, size_kv, mask_q=None, mask_kv=None, ds_q=(1, 1), ds_kv=(1, 1)):
        """query: [N, C, Hq*Wq], key/value: [N, C, Hk*Wk]; flow: [N, Hq, Wq, 4] = (x, y) target in B's
        cells and (log var x, log var y); masks [N, H, W] bool or None; ds_*: level-0 pooling per image.

        Returns the message [N, C, Hq*Wq].
        """
        n = query.shape[0]
        hq, wq = size_q
        query, key, value = (x.reshape(n, -1, h, w) for x, (h, w) in ((query, size_q), (key, size_kv), (value, size_kv)))
        centre = flow[..., :2].permute(0, 3, 1, 2)
        sigma = torch.exp(0.5 * flow[..., 2:]) * self.radius_scale
        span = torch.clamp(2 * sigma / self.samples_per_axis, min=1).permute(0, 3, 1, 2)

        pooled_mask_q = min_pool(mask_q, ds_q).flatten(1) if mask_q is not None else None
        pooled_mask_kv = min_pool(mask_kv, ds_kv).flatten(1) if mask_kv is not None else None
        coarsest = full_attention(
            F.avg_pool2d(query, ds_q, ds_q).flatten(2), F.avg_pool2d(key, ds_kv, ds_kv).flatten(2),
            F.avg_pool2d(value, ds_kv, ds_kv).flatten(2), self.num_heads, pooled_mask_q, pooled_mask_kv, self.temp)
        messages = [coarsest.reshape(n, self.d_model, hq // ds_q[0], wq // ds_q[1])]
        for level_stride in (2, 1):
            group_stride = level_stride * self.group_size
            messages.append(self.local_attention(
                F.avg_pool2d(query, level_stride) if level_stride > 1 else query,
                F.avg_pool2d(key, level_stride) if level_stride > 1 else key,
                F.avg_pool2d(value, level_stride) if level_stride > 1 else value,
                F.avg_pool2d(centre, group_stride, group_stride) / level_stride,
                F.avg_pool2d(span, group_stride, group_stride),
                min_pool(mask_q, (level_stride, level_stride)) if mask_q is not None else None))
        fused = torch.cat([F.interpolate(m, size=(hq, wq), mode="nearest") for m in messages], 1)
        return self.merge_head(fused.flatten(2))

    def local_attention(self, query, key, value, centre, span, mask_q=None):
        """query: [N, C, h, w] (h, w multiples of the group size), key/value: [N, C, hk, wk];
        centre, span: [N, 2, h/g, w/g] per query group, in this level's key cells.

        mask_q: [N, h, w] or None. As released, the sample mask is read from the *query* image's mask
        grid at the sample's normalised position. Returns [N, C, h, w] (in the released order, see below).
        """
        n, channels, h, w = query.shape
        hk, wk = key.shape[2:]
        g = self.group_size
        head_dim = channels // self.num_heads
        groups = (h // g) * (w // g)
        # sample positions [N, groups, R², 2] in key cells; cell j covers [j, j+1) (align_corners=False)
        centre = centre.flatten(2).transpose(1, 2)[:, :, None]
        span = span.flatten(2).transpose(1, 2)[:, :, None]
        position = centre + self.sample_offset.to(centre.dtype) * span
        grid = position / position.new_tensor([wk / 2, hk / 2]) - 1
        # keys and values of each head sampled in one pass: [N, heads, groups, R², 2D]
        table = torch.cat([key.reshape(n, self.num_heads, head_dim, hk, wk),
                           value.reshape(n, self.num_heads, head_dim, hk, wk)], 2).permute(0, 3, 4, 1, 2)
        sampled = bilinear_heads(table, grid)
        keys, values = sampled[..., :head_dim], sampled[..., head_dim:]
        # queries grouped: [N, heads, groups, g², D], group-major then row-major inside the group
        grouped = query.reshape(n, self.num_heads, head_dim, h // g, g, w // g, g).permute(0, 1, 3, 5, 4, 6, 2)
        grouped = grouped.reshape(n, self.num_heads, groups, g * g, head_dim)
        logits = (grouped * head_dim ** -0.5) @ keys.transpose(-1, -2)
        if mask_q is not None:
            sample_valid = F.grid_sample(mask_q[:, None].to(grid.dtype), grid, mode="nearest", align_corners=False) > 0.5
            logits = logits.masked_fill(~sample_valid[:, :, :, None, :], MASKED_LOGIT)
        out = torch.softmax(logits, -1) @ values
        # As released (and verified against the official outputs), the group-major (group, member) order is
        # read back as a row-major grid without undoing the grouping: a fixed permutation of the local
        # messages that the trained merge layers expect.
        out = out.permute(0, 1, 4, 2, 3)
        return out.reshape(n, channels, h, w)
