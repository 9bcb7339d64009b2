"""ASpanFormer parity with the official outputs (shared/parity/aspanformer_*.ruleB.npz, fill rule B weights).

Tolerances from matchers.md §9.5: features 1e-4 · max|ref|, conf 1e-4 absolute, flows 1e-3, match
indices exact, keypoints 1e-3 px, expec_f 1e-5.
"""
import numpy as np
import pytest
import torch

from matchformer_fill import (PARITY, assert_close, checksum, expected_checksum, forced_pairs, rule_b_base,
                              rule_b_state_dict)
from scenes_hloc.models.aspanformer import build_network

pytestmark = pytest.mark.skipif(not PARITY.is_dir(), reason=f"parity data folder {PARITY} not found (needs shared/ beside the repo)")

VARIANTS = ["indoor", "outdoor"]
# the two ASpanFormer manifests are identical; the checksums are stored under the outdoor name
CHECKSUM_NAME = "aspanformer_outdoor"


def assert_features(actual, reference, what):
    assert_close(actual, reference, 1e-4 * np.abs(reference).max(), what)


@pytest.fixture(scope="module", params=VARIANTS)
def run(request, tmp_path_factory):
    """(reference arrays, network loaded through a Lightning-style file, output dict, captured intermediates)."""
    variant = request.param
    reference = dict(np.load(PARITY / f"aspanformer_{variant}.ruleB.npz"))
    path = tmp_path_factory.mktemp(variant) / f"{variant}.ckpt"
    torch.save({"state_dict": rule_b_state_dict(f"aspanformer_{variant}"), "epoch": 0}, path)
    net, _ = build_network(variant, path, match_threshold=float(reference["coarse_thr"]))
    net.eval()
    captured = {}
    hooks = [getattr(net, name).register_forward_hook(
        lambda module, inputs, output, name=name: captured.__setitem__(name, output))
        for name in ("backbone", "fine_preprocess", "loftr_fine")]
    data = {"image0": torch.from_numpy(reference["image0"]), "image1": torch.from_numpy(reference["image1"])}
    with torch.inference_mode():
        net(data)
    for hook in hooks:
        hook.remove()
    return reference, net, data, captured


def test_fill_rule_b_matches_checksums():
    expected = expected_checksum(CHECKSUM_NAME)
    state = rule_b_state_dict(CHECKSUM_NAME)
    assert sorted(state)[0] == expected["sorted_key0"]
    first = rule_b_base(0, list(state[expected["sorted_key0"]].shape))[:4].astype(np.float32)
    np.testing.assert_array_equal(first, np.float32(expected["sorted_key0_base_first4"]))
    assert checksum(state, CHECKSUM_NAME) == pytest.approx(expected["sum_float64_of_float32_values"], rel=1e-12)


def test_backbone(run):
    ref, _, data, captured = run
    coarse, fine = captured["backbone"]
    assert_features(coarse[0], ref["backbone_c0"], "backbone_c0")
    assert_features(coarse[1], ref["backbone_c1"], "backbone_c1")
    crop = ref["backbone_f0_crop"].shape[1:]
    assert_features(fine[0, :, :crop[0], :crop[1]], ref["backbone_f0_crop"], "backbone_f0_crop")
    assert_features(fine[1, :, :crop[0], :crop[1]], ref["backbone_f1_crop"], "backbone_f1_crop")
    stats = [fine[0].double().sum(), fine[0].double().abs().sum(), fine[1].double().sum(), fine[1].double().abs().sum()]
    np.testing.assert_allclose([float(s) for s in stats], ref["backbone_f_stats"], rtol=1e-4)
    assert tuple(data["hw0_c"]) == tuple(ref["hw0_c"]) and tuple(data["hw0_f"]) == tuple(ref["hw0_f"])


def test_coarse_transformer_and_flow(run):
    ref, _, data, _ = run
    assert data["ds0"] == list(ref["ds"]) and data["ds1"] == list(ref["ds"])
    assert_features(data["feat_c0"][0], ref["feat_c0"], "feat_c0")
    assert_features(data["feat_c1"][0], ref["feat_c1"], "feat_c1")
    assert_close(torch.stack(data["predict_flow"]), ref["predict_flow"], 1e-3, "predict_flow")


def test_conf_matrix(run):
    ref, net, data, _ = run
    assert net.coarse_matching.temperature.item() == float(ref["temperature"])
    conf = data["conf_matrix"][0].double()
    step = int(ref["conf_rows_step"])
    assert_close(conf[::step], ref["conf_matrix_rows"], 1e-4, "conf_matrix rows")
    assert_close(conf.amax(1), ref["conf_row_max"], 1e-4, "conf row max")
    assert_close(conf.amax(0), ref["conf_col_max"], 1e-4, "conf column max")
    # arg-maxima may only differ between near-equal candidates
    assert_close(conf.gather(1, torch.from_numpy(ref["conf_row_argmax"])[:, None])[:, 0], ref["conf_row_max"], 2e-4,
                 "conf at the reference row argmax")
    assert_close(conf.gather(0, torch.from_numpy(ref["conf_col_argmax"])[None])[0], ref["conf_col_max"], 2e-4,
                 "conf at the reference column argmax")
    assert float(conf.sum()) == pytest.approx(float(ref["conf_sum"]), rel=1e-5)


def test_matches(run):
    ref, _, data, _ = run
    for key in ("b_ids", "i_ids", "j_ids"):
        np.testing.assert_array_equal(data[key].numpy(), ref[key], err_msg=key)
    for key in ("mkpts0_c", "mkpts1_c", "mkpts0_f", "mkpts1_f"):
        assert_close(data[key], ref[key], 1e-3, key)
    assert_close(data["mconf"], ref["mconf"], 1e-4, "mconf")
    assert_close(data["expec_f"], ref["expec_f"], 1e-5, "expec_f")


def test_fine_stage_of_matches(run):
    ref, _, _, captured = run
    count = len(ref["fine_pre0_first64"])
    for index, (pre, transformed) in enumerate(zip(captured["fine_preprocess"], captured["loftr_fine"])):
        assert_features(pre[:count], ref[f"fine_pre{index}_first64"], f"fine_pre{index}")
        assert_features(transformed[:count], ref[f"fine_tr{index}_first64"], f"fine_tr{index}")


def test_forced_pairs_fine_stage(run):
    """Fine preprocessing, transformer and matching on the 24 stored forced coarse pairs."""
    ref, net, data, _ = run
    forced = forced_pairs(ref, data)
    with torch.inference_mode():
        pre0, pre1 = net.fine_preprocess(data["feat_f0"], data["feat_f1"], data["feat_c0"], data["feat_c1"], forced)
        tr0, tr1 = net.loftr_fine(pre0, pre1)
        net.fine_matching(tr0, tr1, forced)
    for windows, key in ((pre0, "forced_fine_pre0"), (pre1, "forced_fine_pre1"),
                         (tr0, "forced_fine_tr0"), (tr1, "forced_fine_tr1")):
        assert_features(windows, ref[key], key)
    assert_close(forced["expec_f"], ref["forced_expec_f"], 1e-5, "forced_expec_f")
    assert_close(forced["mkpts0_f"], ref["forced_mkpts0_f"], 1e-3, "forced_mkpts0_f")
    assert_close(forced["mkpts1_f"], ref["forced_mkpts1_f"], 1e-3, "forced_mkpts1_f")
