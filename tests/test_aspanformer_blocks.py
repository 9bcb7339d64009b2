"""ASpanFormer blocks whose fast forms must equal the plain ones: the per-head bilinear gather (against
grid_sample, values and gradients), the chunked fine transformer, the float32 channel layer norm."""
import torch
import torch.nn.functional as F

from scenes_hloc.models.aspanformer_attention import LayerNorm2d, bilinear_heads
from scenes_hloc.models.loftr_transformer import WINDOW_CHUNK, LocalFeatureTransformer


def grid_sample_heads(table, grid):
    """The reference: grid_sample of the [N, heads*F, H, W] image, rearranged to [N, heads, G, S, F]."""
    n, height, width, heads, features = table.shape
    image = table.permute(0, 3, 4, 1, 2).reshape(n, heads * features, height, width)
    sampled = F.grid_sample(image, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return sampled.reshape(n, heads, features, *grid.shape[1:3]).permute(0, 1, 3, 4, 2)


def test_bilinear_heads_equals_grid_sample_with_gradients():
    generator = torch.Generator().manual_seed(0)
    table = torch.randn(2, 7, 9, 4, 6, generator=generator, dtype=torch.float64, requires_grad=True)
    # positions well outside the image too, where zero padding applies to some corners or all
    grid = (torch.rand(2, 5, 16, 2, generator=generator, dtype=torch.float64) * 2.6 - 1.3).requires_grad_()
    ours, reference = bilinear_heads(table, grid), grid_sample_heads(table, grid)
    assert ours.shape == (2, 4, 5, 16, 6)
    torch.testing.assert_close(ours, reference, rtol=1e-12, atol=1e-12)
    weights = torch.randn(ours.shape, generator=generator, dtype=torch.float64)
    ours_grads = torch.autograd.grad((ours * weights).sum(), (table, grid))
    reference_grads = torch.autograd.grad((reference * weights).sum(), (table, grid))
    for mine, theirs in zip(ours_grads, reference_grads):
        torch.testing.assert_close(mine, theirs, rtol=1e-10, atol=1e-10)


def test_fine_transformer_chunks_change_nothing():
    torch.manual_seed(0)
    transformer = LocalFeatureTransformer().eval()
    count = 2 * WINDOW_CHUNK + 5
    feat0, feat1 = torch.randn(count, 25, 128), torch.randn(count, 25, 128)
    with torch.no_grad():
        chunked = transformer(feat0, feat1)
        whole = transformer.transform(feat0, feat1)
    for a, b in zip(chunked, whole):
        assert a.shape == (count, 25, 128)
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_layer_norm_stays_float32_under_autocast():
    torch.manual_seed(0)
    norm = LayerNorm2d(32)
    x = torch.randn(1, 32, 5, 6) * 3 + 1
    with torch.autocast("cpu", dtype=torch.bfloat16):
        fast = norm(x.bfloat16())
    assert fast.dtype == torch.float32
    torch.testing.assert_close(fast, norm(x.bfloat16().float()))
    assert torch.allclose(fast.mean(1), torch.zeros(1, 5, 6), atol=1e-5)
