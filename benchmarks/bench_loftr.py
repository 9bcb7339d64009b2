"""Speed of LoFTR on one 640x480 pair: exact (fp32) and fast (bf16) mode, and kornia.feature.LoFTR with the
same weights.

    python benchmarks/bench_loftr.py [--device cpu] [--threads 2] [--variants outdoor indoor indoor_new]
        [--weights-dir DIR] [--runs 3] [--match-thresholds T [T ...]] [--profile]

Same table as benchmarks/bench_matchformer.py (see there for the columns), plus a ``kornia`` row per variant:
kornia's LoFTR built with the same weights, fp32, timed the same way; its ``agree`` column is the share of
this package's exact matches that kornia reproduces within 1 px. Weights: ``outdoor_ds.ckpt`` /
``indoor_ds.ckpt`` / ``indoor_ds_new.ckpt`` from ``--weights-dir`` when present, else fill rule B over the
network's keys (tests/matchformer_fill.py). Under rule B almost no match passes 0.2, so the default
thresholds are then 0.2 (what the official timings measure) and 0 (every mutual nearest neighbour refined).
"""
import argparse
import copy
import sys
import tempfile

import torch
from kornia.feature import LoFTR as KorniaLoFTR
from kornia.feature.loftr.loftr import default_cfg

from bench_matchformer import (REPO, agreement, common_arguments, report_modes, start_report, threshold_argument,
                              thresholds, time_forward, weights_file)
from scenes_hloc.models.checkpoint import read_checkpoint
from scenes_hloc.models.loftr import VARIANTS, Matcher, build_network


def rule_b_payload(variant):
    sys.path.insert(0, str(REPO / "tests"))
    from matchformer_fill import rule_b_fill

    network, _ = build_network(variant)
    return {"state_dict": {f"matcher.{k}": v for k, v in rule_b_fill(network.state_dict()).items()}}


class KorniaContract(torch.nn.Module):
    """kornia's LoFTR behind the package's contract (it refines its image1: swap in and out)."""

    def __init__(self, variant, path, threshold):
        super().__init__()
        config = copy.deepcopy(default_cfg)
        config["coarse"]["temp_bug_fix"] = not VARIANTS[variant]["original_encoding"]
        config["match_coarse"]["thr"] = threshold
        self.model = KorniaLoFTR(pretrained=None, config=config)
        state, _ = read_checkpoint(path)
        self.model.load_state_dict(state)
        self.model.eval()

    @torch.inference_mode()
    def forward(self, data):
        out = self.model({"image0": data["image1"], "image1": data["image0"]})
        return {"keypoints0": out["keypoints1"], "keypoints1": out["keypoints0"], "scores": out["confidence"]}


def main(argv=None):
    parser = threshold_argument(common_arguments(argparse.ArgumentParser(description=__doc__.splitlines()[0])))
    parser.add_argument("--variants", nargs="+", default=["outdoor", "indoor_new"], choices=list(VARIANTS))
    args = parser.parse_args(argv)
    device, pair, peaks = start_report(args)
    with tempfile.TemporaryDirectory() as scratch:
        for variant in args.variants:
            path, kind = weights_file(VARIANTS[variant]["file"], args.weights_dir, scratch,
                                      lambda: rule_b_payload(variant))
            for threshold in thresholds(args, kind):
                name = f"{variant}@{threshold:g}"
                options = {"variant": variant, "weights": str(path), "match_threshold": threshold}
                outputs = report_modes(name, kind, lambda mode: Matcher({**options, "precision": mode}),
                                       pair, device, peaks, args)
                kornia = KorniaContract(variant, path, threshold).to(device)
                seconds, memory, out = time_forward(kornia, pair, device, args.runs)
                print(f"{name:<12} {kind:<8} {'kornia':<5} {'':>11} {'':>7} {seconds:>7.3f} {'':>8} {'':>7} "
                      f"{memory / 2 ** 20:>9.0f} {len(out['scores']):>8} {100 * agreement(outputs['fp32'], out):>5.1f}%",
                      flush=True)


if __name__ == "__main__":
    main()
