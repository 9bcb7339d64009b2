"""Coarse matching: the two streamed passes over row blocks give the matches (and, where asked, the
confidences) of the two-softmax form, on both of their paths (one exp for bounded similarities, the online
softmax otherwise) and with the second pass over the match candidates only; the chunked argmax is torch's; an
untrained transformer layer is skipped without changing anything."""
import pytest
import torch

from scenes_hloc.models.coarse_matching import CoarseMatching, first_argmax
from scenes_hloc.models.loftr_transformer import EncoderLayer

BASE = {"hw0_i": (48, 64), "hw0_c": (6, 8), "hw1_c": (6, 8)}


def test_first_argmax_is_torchs_with_ties_and_a_tail():
    generator = torch.Generator().manual_seed(0)
    x = torch.randn(6, 200, generator=generator)  # 3 chunks of 64 and a tail of 8
    x[0] = 1.0                        # all tied: the first column
    x[1, 3] = x[1, 150] = 9.0          # tied across chunks
    x[2, 197] = 9.0                    # the maximum in the tail
    x[3, 70] = x[3, 195] = 9.0         # tied between a chunk and the tail: the chunk's
    x[4, :] = float("-inf")            # a fully masked row
    x[4, 130] = -1e9
    best, index = first_argmax(x)
    assert torch.equal(index, x.argmax(1))
    assert torch.equal(best, x.amax(1))
    assert index[:4].tolist() == [0, 3, 197, 70]
    narrow = torch.randn(3, 40, generator=generator)  # narrower than one chunk
    assert torch.equal(first_argmax(narrow)[1], narrow.argmax(1))


@pytest.mark.parametrize("temperature", [40.0, 60.0])  # 2 x 40 inside exp's range: one exp; 2 x 60 is not
def test_streamed_matches_equal_the_two_softmax_form(temperature):
    generator = torch.Generator().manual_seed(1)
    f0 = torch.nn.functional.normalize(torch.randn(2, 48, 16, generator=generator), dim=-1)
    f1 = torch.nn.functional.normalize(f0[:, torch.randperm(48, generator=generator)]
                                       + 0.3 * torch.randn(2, 48, 16, generator=generator), dim=-1)
    f0, f1 = f0 * 4, f1 * 4  # unit length times the square root of C, as XFeat-LoFTR's features
    matcher = CoarseMatching({"thr": 0.05, "border_rm": 0, "learnable_temperature": True,
                              "initial_temperature": temperature})
    reference, with_matrix, matches_only = dict(BASE), dict(BASE), dict(BASE)
    matcher(f0.clone().requires_grad_(), f1, reference)
    with torch.no_grad():
        matcher(f0, f1, with_matrix)
        only = CoarseMatching({**matcher.config, "conf_matrix": False})
        only.load_state_dict(matcher.state_dict())
        only(f0, f1, matches_only)
    torch.testing.assert_close(with_matrix["conf_matrix"], reference["conf_matrix"].detach(), rtol=1e-4, atol=1e-7)
    assert "conf_matrix" not in matches_only
    assert len(reference["i_ids"]) > 10
    for other in (with_matrix, matches_only):
        for key in ("b_ids", "i_ids", "j_ids"):
            assert torch.equal(other[key], reference[key]), key
        torch.testing.assert_close(other["mconf"], reference["mconf"], rtol=1e-4, atol=1e-7)
    for alike0, alike1 in ((False, True), (True, False)):
        # every cell of one image alike: no row (or no column) softmax reaches the threshold, no second pass
        none = dict(BASE)
        with torch.no_grad():
            only(f0[:, :1].expand_as(f0).contiguous() if alike0 else f0,
                 f1[:, :1].expand_as(f1).contiguous() if alike1 else f1, none)
        assert len(none["i_ids"]) == 0


def test_untrained_transformer_layer_is_skipped_and_a_trained_one_is_not():
    torch.manual_seed(0)
    layer = EncoderLayer(16, 4)
    x, source = torch.randn(1, 10, 16), torch.randn(1, 12, 16)
    torch.nn.init.zeros_(layer.norm2.weight)
    with torch.no_grad():
        assert layer(x, source) is x
    assert torch.equal(layer(x, source), x)  # with gradients it runs, and adds nothing
    torch.nn.init.constant_(layer.norm2.bias, 0.1)
    with torch.no_grad():
        assert not torch.allclose(layer(x, source), x)


def test_blocked_dual_softmax_matches_two_softmax_form_with_masks():
    generator = torch.Generator().manual_seed(0)
    f0 = torch.randn(2, 6 * 8, 32, generator=generator) * 3
    f1 = torch.randn(2, 6 * 8, 32, generator=generator) * 3
    mask0 = torch.ones(2, 6, 8, dtype=torch.bool)
    mask1 = torch.ones(2, 6, 8, dtype=torch.bool)
    mask0[0, 4:], mask1[1, :, 5:] = False, False
    matcher = CoarseMatching({"thr": 0.01, "border_rm": 1})
    fast, matches_only, reference = dict(BASE), dict(BASE), dict(BASE)
    with torch.no_grad():
        matcher(f0, f1, fast, mask0.flatten(1), mask1.flatten(1))
        CoarseMatching({**matcher.config, "conf_matrix": False})(f0, f1, matches_only, mask0.flatten(1),
                                                                 mask1.flatten(1))
    matcher(f0.requires_grad_(), f1, reference, mask0.flatten(1), mask1.flatten(1))
    torch.testing.assert_close(fast["conf_matrix"], reference["conf_matrix"].detach(), rtol=1e-4, atol=1e-7)
    assert len(fast["i_ids"]) > 0
    for key in ("b_ids", "i_ids", "j_ids"):
        assert torch.equal(fast[key], reference[key]), key
        assert torch.equal(matches_only[key], reference[key]), key
    rows, cols = fast["i_ids"], fast["j_ids"]
    assert ((rows // 8 >= 1) & (rows % 8 >= 1) & (cols // 8 >= 1) & (cols % 8 >= 1)).all()
    assert not ((fast["b_ids"] == 0) & (rows // 8 >= 3)).any()  # border of the valid rows 0..3
