"""MatchFormer parity with the official outputs (shared/parity/*.ruleB.npz, fill rule B weights)."""
import numpy as np
import pytest
import torch

from matchformer_fill import (PARITY, assert_close, checksum, expected_checksum, forced_pairs, rule_b_base,
                              rule_b_state_dict)
from scenes_hloc.models.matchformer import build_network

pytestmark = pytest.mark.skipif(not PARITY.is_dir(), reason=f"parity data folder {PARITY} not found (needs shared/ beside the repo)")

VARIANTS = ["lite_la", "large_la", "lite_sea", "large_sea"]


@pytest.fixture(scope="module", params=VARIANTS)
def run(request, tmp_path_factory):
    """(variant, reference arrays, network loaded through a checkpoint file, its output dict)."""
    variant = request.param
    name = f"matchformer_{variant}"
    reference = dict(np.load(PARITY / f"{name}.ruleB.npz"))
    path = tmp_path_factory.mktemp(name) / "official-layout.ckpt"
    torch.save(rule_b_state_dict(name), path)
    net, _ = build_network(variant, path, match_threshold=float(reference["coarse_thr"]))
    net.eval()
    data = {"image0": torch.from_numpy(reference["image0"]), "image1": torch.from_numpy(reference["image1"])}
    with torch.inference_mode():
        net(data)
    return variant, reference, net, data


@pytest.mark.parametrize("variant", VARIANTS)
def test_fill_rule_b_matches_checksums(variant):
    name = f"matchformer_{variant}"
    expected = expected_checksum(name)
    state = rule_b_state_dict(name)
    assert sorted(state)[0] == expected["sorted_key0"]
    # the stored first values are the float32 casts
    first = rule_b_base(0, list(state[expected["sorted_key0"]].shape))[:4].astype(np.float32)
    np.testing.assert_array_equal(first, np.float32(expected["sorted_key0_base_first4"]))
    assert checksum(state) == pytest.approx(expected["sum_float64_of_float32_values"], rel=1e-12)


def test_features(run):
    _, ref, _, data = run
    for key in ("feat_c0", "feat_c1"):
        assert_close(data[key][0], ref[key], 1e-4 * np.abs(ref[key]).max(), key)
    for side in ("0", "1"):
        crop = ref[f"feat_f{side}_crop"]
        assert_close(data[f"feat_f{side}"][0, :, :crop.shape[1], :crop.shape[2]], crop,
                     1e-4 * np.abs(crop).max(), f"feat_f{side} crop")
    fine = [data["feat_f0"][0].double(), data["feat_f1"][0].double()]
    stats = [fine[0].sum(), fine[0].abs().sum(), fine[1].sum(), fine[1].abs().sum()]
    np.testing.assert_allclose([float(s) for s in stats], ref["feat_f_stats"], rtol=1e-4)
    assert tuple(data["hw0_c"]) == tuple(ref["hw0_c"]) and tuple(data["hw0_f"]) == tuple(ref["hw0_f"])


def test_coarse_matches(run):
    _, ref, _, data = run
    conf = data["conf_matrix"][0].double().numpy()
    relative = np.abs(conf - ref["conf_matrix"]) / np.abs(ref["conf_matrix"]).clip(min=1e-30)
    assert relative.max() <= 1e-3, f"conf_matrix relative error {relative.max():.3g}"
    for key in ("b_ids", "i_ids", "j_ids"):
        np.testing.assert_array_equal(data[key].numpy(), ref[key], err_msg=key)
    for key in ("mkpts0_c", "mkpts1_c"):
        assert_close(data[key], ref[key], 1e-3, key)
    np.testing.assert_allclose(data["mconf"].numpy(), ref["mconf"], rtol=1e-3)


def test_fine_matches(run):
    _, ref, _, data = run
    assert_close(data["expec_f"], ref["expec_f"], 1e-5, "expec_f")
    for key in ("mkpts0_f", "mkpts1_f"):
        assert_close(data[key], ref[key], 1e-3, key)


def test_forced_pairs_fine_stage(run):
    """Fine preprocessing/matching on the 24 stored forced coarse pairs."""
    _, ref, net, data = run
    forced = forced_pairs(ref, data)
    with torch.inference_mode():
        windows0, windows1 = net.fine_preprocess(data["feat_f0"], data["feat_f1"], data["feat_c0"], data["feat_c1"], forced)
        net.fine_matching(windows0, windows1, forced)
    for windows, key in ((windows0, "forced_fine_feat0"), (windows1, "forced_fine_feat1")):
        assert_close(windows, ref[key], 1e-4 * np.abs(ref[key]).max(), key)
    assert_close(forced["expec_f"], ref["forced_expec_f"], 1e-5, "forced_expec_f")
    assert_close(forced["mkpts0_f"], ref["forced_mkpts0_f"], 1e-3, "forced_mkpts0_f")
    assert_close(forced["mkpts1_f"], ref["forced_mkpts1_f"], 1e-3, "forced_mkpts1_f")
