"""MatchFormer building blocks: tiling is only a schedule, and the training (autograd) path agrees."""
import pytest
import torch

from scenes_hloc.models import linear_attention as la
from scenes_hloc.models.matchformer import MatchFormer, network_config


def reference_linear_attention(q, k, v, heads, eps=1e-6):
    """The fact sheet's formula, literally (with the 1/n_v and *n_v guard)."""
    B, L, C = q.shape
    n_v = k.shape[1]
    phi_q = (torch.nn.functional.elu(q) + 1).view(B, L, heads, C // heads)
    phi_k = (torch.nn.functional.elu(k) + 1).view(B, n_v, heads, C // heads)
    values = v.view(B, n_v, heads, C // heads) / n_v
    kv = torch.einsum("bshd,bshv->bhdv", phi_k, values)
    z = 1 / (torch.einsum("blhd,bhd->blh", phi_q, phi_k.sum(1)) + eps)
    return (torch.einsum("blhd,bhdv,blh->blhv", phi_q, kv, z) * n_v).reshape(B, L, C)


def test_linear_attention_matches_formula():
    generator = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 50, 64, generator=generator, dtype=torch.float64) for _ in range(3))
    torch.testing.assert_close(la.linear_attention(q, k, v, 8), reference_linear_attention(q, k, v, 8))


@pytest.mark.parametrize("variant", ["lite_la", "lite_sea"])
def test_tiles_and_autograd_path_agree(variant):
    torch.manual_seed(0)
    images = {"image0": torch.rand(1, 1, 64, 64), "image1": torch.rand(1, 1, 64, 64)}
    whole = MatchFormer(network_config(variant, tile_tokens=10 ** 9)).eval()
    tiled = MatchFormer(network_config(variant, tile_tokens=64)).eval()
    tiled.load_state_dict(whole.state_dict())
    with torch.inference_mode():
        coarse, fine = whole.backbone(torch.cat(list(images.values())))
        coarse_tiled, fine_tiled = tiled.backbone(torch.cat(list(images.values())))
    coarse_grad, fine_grad = tiled.backbone(torch.cat(list(images.values())))
    for other in (coarse_tiled, coarse_grad.detach()):
        torch.testing.assert_close(other, coarse, rtol=1e-4, atol=1e-4 * coarse.abs().max().item())
    for other in (fine_tiled, fine_grad.detach()):
        torch.testing.assert_close(other, fine, rtol=1e-4, atol=1e-4 * fine.abs().max().item())
    (coarse_grad.sum() + fine_grad.sum()).backward()
    assert tiled.backbone.AttentionBlock1.block[0].mlp.fc1.weight.grad is not None
