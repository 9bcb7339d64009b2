"""Linear attention (Katharopoulos et al.) with the elu+1 feature map, as used by LoFTR-family models.

The computation is split into a key/value *summary* (per-head ``Σ φ(K_s) V_sᵀ`` and ``Σ φ(K_s)``) and a
*query* step, so that callers can build the summary tile by tile, swap summaries between the two images
of a batch for cross-attention, and query in tiles that stay in cache.

The per-head summaries are kept as full ``[C, C]`` products and masked to their block diagonal: one
large matrix product is much faster on CPUs than ``heads`` tiny ones, and the masked matrix lets the
query step produce numerator and denominator of every head with a single product.

The released models compute ``φ(Q)·Σ φ(K)(V/n) · n / (φ(Q)·Σ φ(K) + eps)``; the ``1/n`` and ``·n``
cancel exactly (they only guard fp16 overflow), so they are left out here.
"""
import torch
import torch.nn.functional as F


def elu_feature_map(x):
    return F.elu(x) + 1


def kv_summary(phi_k, v):
    """Unmasked summary of one tile of keys/values.

    phi_k: [B, n, C] feature-mapped keys, v: [B, n, C] values.
    Returns (kv [B, C, C] = φ(K)ᵀ V over all channel pairs, k_sum [B, C]); sums over tiles add up.
    """
    return phi_k.transpose(1, 2) @ v, phi_k.sum(1)


def query_matrix(kv, k_sum, num_heads):
    """[B, C, C + heads]: block-diagonal part of ``kv`` next to the per-head key sums.

    Multiplying φ(Q) [B, n, C] by it gives every head's numerator (first C columns) and its
    denominator (last ``heads`` columns).
    """
    B, C, _ = kv.shape
    head_of_channel = torch.arange(C, device=kv.device) // (C // num_heads)
    same_head = head_of_channel[:, None] == head_of_channel[None, :]
    heads = torch.arange(num_heads, device=kv.device)
    k_sum_by_head = k_sum[:, :, None] * (head_of_channel[:, None] == heads[None, :])
    return torch.cat([kv * same_head, k_sum_by_head], 2)


def query(phi_q, matrix, num_heads, eps=1e-6):
    """Attention output for a tile of queries.

    phi_q: [B, n, C] feature-mapped queries, matrix: from ``query_matrix``. Returns [B, n, C].
    """
    B, n, C = phi_q.shape
    out = phi_q @ matrix
    numerator = out[..., :C].reshape(B, n, num_heads, C // num_heads)
    return (numerator / (out[..., C:, None] + eps)).reshape(B, n, C)


def linear_attention(q, k, v, num_heads, q_mask=None, kv_mask=None, eps=1e-6):
    """Multi-head linear attention; heads are contiguous channel chunks.

    q: [B, L, C], k and v: [B, S, C]; q_mask [B, L], kv_mask [B, S] (True = valid) zero the
    corresponding rows, as in LoFTR. Returns [B, L, C].
    """
    phi_q, phi_k = elu_feature_map(q), elu_feature_map(k)
    if q_mask is not None:
        phi_q = phi_q * q_mask[:, :, None]
    if kv_mask is not None:
        phi_k = phi_k * kv_mask[:, :, None]
        v = v * kv_mask[:, :, None]
    kv, k_sum = kv_summary(phi_k, v)
    return query(phi_q, query_matrix(kv, k_sum, num_heads), num_heads, eps=eps)
