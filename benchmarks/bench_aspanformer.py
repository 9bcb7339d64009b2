"""Speed of ASpanFormer (indoor / outdoor test configs) on one 640x480 pair: exact (fp32) and fast (bf16) mode.

    python benchmarks/bench_aspanformer.py [--device cpu] [--threads 2] [--variants indoor outdoor]
        [--weights-dir DIR] [--runs 3] [--match-thresholds T [T ...]] [--profile]

Same table as benchmarks/bench_matchformer.py (see there for the columns). Weights: ``indoor.ckpt`` /
``outdoor.ckpt`` from ``--weights-dir`` (the extracted ``weights/`` folder of weights_aspanformer.tar) when
present, else fill rule B of the parity tests. One pair of rows per coarse threshold (the variant column
says which): by default 0.2 with official weights; under rule B both 0.2 and 0. At 0.2 almost no rule-B
match passes, so that row times what the official timings (their test config, threshold 0.2) measure; at 0
every mutual nearest neighbour (thousands) is refined by the fine stage, which measures the fine stage
and the fast mode's agreement on many matches.
"""
import argparse
import tempfile

from bench_matchformer import (common_arguments, report_modes, rule_b_state_dict, start_report, threshold_argument,
                              thresholds, weights_file)
from scenes_hloc.models.aspanformer import VARIANTS, Matcher


def main(argv=None):
    parser = threshold_argument(common_arguments(argparse.ArgumentParser(description=__doc__.splitlines()[0])))
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    args = parser.parse_args(argv)
    device, pair, peaks = start_report(args)
    with tempfile.TemporaryDirectory() as scratch:
        for variant in args.variants:
            path, kind = weights_file(VARIANTS[variant]["file"], args.weights_dir, scratch,
                                      lambda: {"state_dict": rule_b_state_dict(f"aspanformer_{variant}")})
            for threshold in thresholds(args, kind):
                report_modes(f"{variant}@{threshold:g}", kind,
                             lambda mode: Matcher({"variant": variant, "weights": str(path), "precision": mode,
                                                   "match_threshold": threshold}),
                             pair, device, peaks, args)


if __name__ == "__main__":
    main()
