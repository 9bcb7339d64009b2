"""LoFTR's local feature transformer: linear-attention self and cross layers.

One block, two uses: LoFTR's coarse transformer (``loftr_coarse``: the two coarse feature maps as long
sequences, with padding masks) and the fine transformer of LoFTR and ASpanFormer (``loftr_fine``: the W x W
windows of every coarse match, each window its own short sequence).
"""
import torch
import torch.nn as nn

from ..config import merge
from .linear_attention import elu_feature_map, linear_attention

WINDOW_CHUNK = 128

default_config = {
    "d_model": 128,
    "nhead": 8,
    "layer_names": ["self", "cross"],
}


def windowed_linear_attention(q, k, v, num_heads, eps=1e-6):
    """Per-head linear attention (elu+1 feature map) for many short sequences.

    q: [M, L, C], k, v: [M, S, C] -> [M, L, C]. With sequences this short, per-head [D, D] summaries are
    far smaller than the block-diagonal [C, C] form of ``linear_attention``.
    """
    m, length, channels = q.shape
    head_dim = channels // num_heads
    phi_q = elu_feature_map(q).reshape(m, length, num_heads, head_dim)
    phi_k = elu_feature_map(k).reshape(m, -1, num_heads, head_dim)
    v = v.reshape(m, -1, num_heads, head_dim)
    kv = torch.einsum("mshd,mshe->mhde", phi_k, v)
    normaliser = torch.einsum("mlhd,mhd->mlh", phi_q, phi_k.sum(1)) + eps
    out = torch.einsum("mlhd,mhde->mlhe", phi_q, kv) / normaliser[..., None]
    return out.reshape(m, length, channels)


class EncoderLayer(nn.Module):
    """x <- x + norm2(mlp([x, norm1(merge(attention(x, source)))]))."""

    def __init__(self, d_model, num_heads):
        super().__init__()
        self.num_heads = num_heads
        self.q_proj = nn.Linear(d_model, d_model, bias=False)
        self.k_proj = nn.Linear(d_model, d_model, bias=False)
        self.v_proj = nn.Linear(d_model, d_model, bias=False)
        self.merge = nn.Linear(d_model, d_model, bias=False)
        self.mlp = nn.Sequential(
            nn.Linear(2 * d_model, 2 * d_model, bias=False), nn.ReLU(inplace=True),
            nn.Linear(2 * d_model, d_model, bias=False))
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)

    def is_identity(self):
        """True where the output LayerNorm's gain and bias are zero (how XFeat-LoFTR's layers start)."""
        return not (self.norm2.weight.any() or self.norm2.bias.any())

    def forward(self, x, source, x_mask=None, source_mask=None):
        """x: [M, L, C], source: [M, S, C]; masks [M, L], [M, S] (True = valid) -> [M, L, C]."""
        if not torch.is_grad_enabled() and self.is_identity():
            return x  # an untrained layer of XFeat-LoFTR adds exactly nothing: skipping it saves its cost
        q, k, v = self.q_proj(x), self.k_proj(source), self.v_proj(source)
        if x_mask is None and source_mask is None and k.shape[1] <= k.shape[2]:
            message = windowed_linear_attention(q, k, v, self.num_heads)
        else:  # long sequences: one block-diagonal [C, C] summary per sample is the cheaper form
            message = linear_attention(q, k, v, self.num_heads, x_mask, source_mask)
        message = self.norm1(self.merge(message))
        return x + self.norm2(self.mlp(torch.cat([x, message], -1)))


class LocalFeatureTransformer(nn.Module):
    def __init__(self, config=None):
        super().__init__()
        self.config = conf = merge(default_config, config, source="loftr transformer config")
        if any(name not in ("self", "cross") for name in conf["layer_names"]):
            raise ValueError(f"transformer layer names must be 'self' or 'cross', got {conf['layer_names']}")
        self.layers = nn.ModuleList([EncoderLayer(conf["d_model"], conf["nhead"]) for _ in conf["layer_names"]])

    def forward(self, feat0, feat1, mask0=None, mask1=None):
        """feat0: [M, L, C], feat1: [M, S, C]; masks [M, L], [M, S] (True = valid) -> same shapes.

        Cross layers update image0 from image1, then image1 from the *updated* image0. Many short
        sequences (fine windows) are independent, so they go through in chunks whose activations stay in
        the CPU caches (about twice as fast as one pass over thousands of windows; same results).
        """
        if len(feat0) > WINDOW_CHUNK and mask0 is None and mask1 is None:
            chunks = [self.transform(a, b) for a, b in zip(feat0.split(WINDOW_CHUNK), feat1.split(WINDOW_CHUNK))]
            return torch.cat([a for a, _ in chunks]), torch.cat([b for _, b in chunks])
        return self.transform(feat0, feat1, mask0, mask1)

    def transform(self, feat0, feat1, mask0=None, mask1=None):
        for layer, name in zip(self.layers, self.config["layer_names"]):
            if name == "self":
                feat0, feat1 = layer(feat0, feat0, mask0, mask0), layer(feat1, feat1, mask1, mask1)
            else:
                feat0 = layer(feat0, feat1, mask0, mask1)
                feat1 = layer(feat1, feat0, mask1, mask0)
        return feat0, feat1
