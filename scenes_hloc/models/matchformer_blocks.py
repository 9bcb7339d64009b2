"""MatchFormer encoder stage: patch embedding, LA / SEA attention, mix-FFN, pre-norm blocks.

Tokens are ``[B, H*W, C]`` (row-major grid); the batch holds image0s then image1s, and
cross-attention takes keys/values from the other half. Grids are handed between stages as
channels-last ``[B, C, H, W]`` views of the token tensors, so no layout copies are needed.

Large token grids are processed in row tiles so that the 4x-wide MLP intermediates stay in the CPU
cache (on this class of machine that is worth ~2x over whole-tensor ops); the math is unchanged,
tiles are only a schedule, and everything stays differentiable (under autograd a stage runs as one tile).
"""
import torch
import torch.nn as nn
import torch.nn.functional as F

from . import linear_attention as la


def row_tiles(height, rows_per_tile):
    """[(r0, r1), ...] covering ``range(height)``."""
    return [(r0, min(r0 + rows_per_tile, height)) for r0 in range(0, height, rows_per_tile)]


def swap_halves(x):
    """Exchange image0 and image1 along the batch axis (the keys/values of cross-attention)."""
    return x.roll(x.shape[0] // 2, 0)


def add_tiles(x, tiles):
    """``x`` with token ranges replaced by residual updates: ``tiles`` yields (slice, update).

    Without autograd the updates are added to ``x`` in place (each tile's inputs are consumed before
    it is written); with autograd the results are concatenated instead.
    """
    if not torch.is_grad_enabled():
        for s, update in tiles:
            x[:, s] += update
        return x
    return torch.cat([x[:, s] + update for s, update in tiles], 1)


def conv_activation(x, conv, activation, padding):
    """``activation(conv(x))``, fused by oneDNN on CPU at inference (the activation pass is then free).

    activation: "gelu" (exact erf form) or "sigmoid".
    """
    fusable = x.device.type == "cpu" and torch.backends.mkldnn.is_available() and not (
        torch.is_grad_enabled() and (x.requires_grad or conv.weight.requires_grad))
    if fusable:
        weight, bias = conv.weight.to(x.dtype), conv.bias.to(x.dtype)
        return torch.ops.mkldnn._convolution_pointwise(
            x, weight, bias, list(padding), list(conv.stride), list(conv.dilation), conv.groups,
            activation, [None], "none")
    y = F.conv2d(x, conv.weight.to(x.dtype), conv.bias.to(x.dtype), conv.stride, padding, conv.dilation, conv.groups)
    return F.gelu(y) if activation == "gelu" else torch.sigmoid(y)


def grid_view(tokens, H, W):
    """[B, H*W, C] tokens -> [B, C, H, W] channels-last view (no copy)."""
    return tokens.unflatten(1, (H, W)).permute(0, 3, 1, 2)


def token_view(grid):
    """[B, C, H, W] -> [B, H*W, C]; free for channels-last grids."""
    return grid.permute(0, 2, 3, 1).flatten(1, 2)


class PositionGate(nn.Module):
    """``x * sigmoid(depthwise3x3(x))``: MatchFormer's only positional signal."""

    def __init__(self, dim):
        super().__init__()
        self.pa_conv = nn.Conv2d(dim, dim, 3, padding=1, groups=dim)

    def forward(self, x):
        """x: [B, C, H, W] -> [B, C, H, W]."""
        return x * conv_activation(x, self.pa_conv, "sigmoid", (1, 1))


class PatchEmbed(nn.Module):
    def __init__(self, in_channels, dim, kernel_size, stride):
        super().__init__()
        self.proj = nn.Conv2d(in_channels, dim, kernel_size, stride, kernel_size // 2)
        self.pos = PositionGate(dim)
        self.norm = nn.LayerNorm(dim, eps=1e-5)

    def forward(self, x):
        """x: [B, Cin, H, W] -> (tokens [B, H'*W', dim], H', W')."""
        grid = self.pos(self.proj(x.contiguous(memory_format=torch.channels_last)))
        _, _, H, W = grid.shape
        return self.norm(token_view(grid)), H, W


class DepthwiseConv(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.dwconv = nn.Conv2d(dim, dim, 3, padding=1, groups=dim)


class MixFFN(nn.Module):
    """fc1 -> depthwise 3x3 on the token grid -> GELU -> fc2."""

    def __init__(self, dim, hidden_dim):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden_dim)
        self.dwconv = DepthwiseConv(hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, dim)

    def residual(self, x, norm, H, W, rows_per_tile):
        """``x + mlp(norm(x))``. x: [B, H*W, C] -> [B, H*W, C].

        Sliding window over row tiles: the depthwise conv of rows [r0, r1) needs fc1 outputs of rows
        r0-1 .. r1, so the last two hidden rows are carried to the next tile (each row's fc1 is
        computed once) and the image's top/bottom zero padding is added as explicit zero rows.
        """
        B, _, C = x.shape
        grid = x.unflatten(1, (H, W))
        conv = self.dwconv.dwconv
        zero_row = x.new_zeros(B, 1, W, conv.in_channels)

        def updates():
            carried, next_row = zero_row, 0
            for r0, r1 in row_tiles(H, rows_per_tile):
                last = min(r1 + 1, H)
                hidden = [self.fc1(norm(grid[:, next_row:last]))] if next_row < last else []
                window = torch.cat([carried] + hidden + ([zero_row] if r1 == H else []), 1)
                carried, next_row = window[:, -2:], last
                activated = conv_activation(window.permute(0, 3, 1, 2), conv, "gelu", (0, 1))
                yield slice(r0 * W, r1 * W), self.fc2(token_view(activated))

        return add_tiles(x, updates())


class LinearAttention(nn.Module):
    """LA: multi-head linear attention, no output projection."""

    def __init__(self, dim, num_heads, cross):
        super().__init__()
        self.num_heads, self.cross = num_heads, cross
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)

    def residual(self, x, norm, H, W, rows_per_tile):
        """``x + attn(norm(x))``. x: [B, H*W, C] -> [B, H*W, C].

        Pass 1 projects each tile and accumulates the key/value summary; pass 2 queries it.
        """
        C = x.shape[2]
        weight = torch.cat([self.q.weight, self.kv.weight])
        bias = torch.cat([self.q.bias, self.kv.bias])
        slices = [slice(r0 * W, r1 * W) for r0, r1 in row_tiles(H, rows_per_tile)]
        phi_q_tiles, kv, k_sum = [], 0, 0
        for s in slices:
            qkv = F.linear(norm(x[:, s]), weight, bias)
            phi_q_tiles.append(la.elu_feature_map(qkv[..., :C]))
            tile_kv, tile_k_sum = la.kv_summary(la.elu_feature_map(qkv[..., C:2 * C]), qkv[..., 2 * C:])
            kv, k_sum = kv + tile_kv, k_sum + tile_k_sum
        if self.cross:
            kv, k_sum = swap_halves(kv), swap_halves(k_sum)
        matrix = la.query_matrix(kv, k_sum, self.num_heads)
        return add_tiles(x, ((s, la.query(phi_q, matrix, self.num_heads)) for s, phi_q in zip(slices, phi_q_tiles)))


class SpatialReductionAttention(nn.Module):
    """SEA: softmax attention over keys/values from an ``sr``-times downsampled grid."""

    def __init__(self, dim, num_heads, sr_ratio, cross):
        super().__init__()
        self.num_heads, self.sr_ratio, self.cross = num_heads, sr_ratio, cross
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)
        if sr_ratio > 1:
            self.sr = nn.Conv2d(dim, dim, sr_ratio, sr_ratio)
            self.norm = nn.LayerNorm(dim, eps=1e-5)

    def residual(self, x, norm, H, W, rows_per_tile):
        """``x + attn(norm(x))``. x: [B, H*W, C] -> [B, H*W, C]."""
        B, _, C = x.shape
        heads = self.num_heads
        y = norm(x)
        source = self.norm(token_view(self.sr(grid_view(y, H, W)))) if self.sr_ratio > 1 else y
        kv = self.kv(source)
        if self.cross:
            kv = swap_halves(kv)
        k, v = (t.unflatten(2, (heads, C // heads)).transpose(1, 2) for t in kv.split(C, 2))

        def updates():
            for r0, r1 in row_tiles(H, rows_per_tile):
                s = slice(r0 * W, r1 * W)
                q = self.q(y[:, s]).unflatten(2, (heads, C // heads)).transpose(1, 2)
                attended = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).flatten(2)
                yield s, self.proj(attended)

        return add_tiles(x, updates())


class TransformerBlock(nn.Module):
    """Pre-norm residual block: ``x += attn(norm1(x)); x += mlp(norm_b(x))``.

    The second norm is called ``norm`` in LA checkpoints and ``norm2`` in SEA ones.
    """

    def __init__(self, dim, attention, num_heads, sr_ratio, cross, mlp_ratio=4):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        if attention == "linear":
            self.attn = LinearAttention(dim, num_heads, cross)
            self.mlp_norm_name = "norm"
        else:
            self.attn = SpatialReductionAttention(dim, num_heads, sr_ratio, cross)
            self.mlp_norm_name = "norm2"
        self.add_module(self.mlp_norm_name, nn.LayerNorm(dim, eps=1e-6))
        self.mlp = MixFFN(dim, dim * mlp_ratio)

    def forward(self, x, H, W, rows_per_tile):
        """x: [B, H*W, C] -> [B, H*W, C]."""
        x = self.attn.residual(x, self.norm1, H, W, rows_per_tile)
        return self.mlp.residual(x, getattr(self, self.mlp_norm_name), H, W, rows_per_tile)


class AttentionStage(nn.Module):
    """Patch embedding, three blocks, final LayerNorm (checkpoint name ``AttentionBlock<k>``)."""

    def __init__(self, in_channels, dim, patch_kernel, patch_stride, attention, num_heads, sr_ratio,
                 cross_pattern, tile_tokens):
        super().__init__()
        self.patch_embed = PatchEmbed(in_channels, dim, patch_kernel, patch_stride)
        self.block = nn.ModuleList(
            TransformerBlock(dim, attention, num_heads, sr_ratio, cross) for cross in cross_pattern)
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.tile_tokens = tile_tokens

    def forward(self, x):
        """x: [B, Cin, H, W] -> [B, dim, H/stride, W/stride] (channels-last)."""
        tokens, H, W = self.patch_embed(x)
        rows_per_tile = max(1, self.tile_tokens // (W * tokens.shape[0]))
        if torch.is_grad_enabled() and tokens.requires_grad:
            # training keeps every tile's intermediates for backward anyway, and the backward of each tile's
            # slice of the grid fills a zero tensor of the whole grid: one tile (a full slice is an alias)
            rows_per_tile = H
        for block in self.block:
            tokens = block(tokens, H, W, rows_per_tile)
        return grid_view(self.norm(tokens), H, W)
