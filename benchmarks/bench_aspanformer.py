"""Speed of ASpanFormer (indoor / outdoor test configs) on one 640x480 pair: exact (fp32) and fast (bf16) mode.

    python benchmarks/bench_aspanformer.py [--device cpu] [--threads 2] [--variants indoor outdoor]
        [--weights-dir DIR] [--runs 3] [--match-threshold T] [--profile]

Same table as benchmarks/bench_matchformer.py (see there for the columns). Weights: ``indoor.ckpt`` /
``outdoor.ckpt`` from ``--weights-dir`` (the extracted ``weights/`` folder of weights_aspanformer.tar) when
present, else fill rule B of the parity tests. The threshold defaults to 0.2 with official weights and to 0
(all mutual nearest neighbours, so that agreement is measured on many matches) under rule B; at threshold 0
the fine stage refines every mutual nearest neighbour, which the official timings (threshold 0.2, almost no
rule-B match) do not include.
"""
import argparse
import tempfile

from bench_matchformer import common_arguments, report_modes, rule_b_state_dict, start_report, weights_file
from scenes_hloc.models.aspanformer import VARIANTS, Matcher


def main(argv=None):
    parser = common_arguments(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--match-threshold", type=float, default=None,
                        help="coarse threshold (default: 0.2 official weights, 0 rule B)")
    args = parser.parse_args(argv)
    device, pair, peaks = start_report(args)
    with tempfile.TemporaryDirectory() as scratch:
        for variant in args.variants:
            path, kind = weights_file(VARIANTS[variant]["file"], args.weights_dir, scratch,
                                      lambda: {"state_dict": rule_b_state_dict(f"aspanformer_{variant}")})
            threshold = args.match_threshold if args.match_threshold is not None else 0.2 if kind == "official" else 0.0
            report_modes(variant, kind, lambda mode: Matcher({"variant": variant, "weights": str(path), "precision": mode,
                                                              "match_threshold": threshold}),
                         pair, device, peaks, args)


if __name__ == "__main__":
    main()
