"""Speed of the foundation steps: synthetic rendering (images/s) and evaluation (pairs/s).

    python benchmarks/bench_foundation.py [--config configs/synth_indoor.yaml] [--num-images 200]

Renders a collection into a temporary folder, writes ground-truth matches (from depth) as hloc
files, then times `evaluate` from those files and with the SIFT conf, and prints a table.
"""
import argparse
import tempfile
import time
from pathlib import Path

import torch

from scenes_hloc import evaluate
from scenes_hloc.data import synthetic
from scenes_hloc.data.depth import ground_truth_matches
from scenes_hloc.io.colmap import posed_images, read_model
from scenes_hloc.io.h5 import write_raw_matches
from scenes_hloc.io.pairs import parse_pairs


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", type=Path, default=Path(__file__).parents[1] / "configs/synth_indoor.yaml")
    parser.add_argument("--num-images", type=int, default=200)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "collection"
        start = time.perf_counter()
        synthetic.main(args.config, root, num_images=args.num_images)
        elapsed = time.perf_counter() - start
        rows.append(("synth", f"{args.num_images} images", elapsed, args.num_images / elapsed, "images/s"))

        pairs = parse_pairs(root / "pairs-test.txt")
        start = time.perf_counter()
        sift = evaluate.main(root / "images", root / "sparse", root / "pairs-test.txt", conf="sift")
        elapsed = time.perf_counter() - start
        rows.append(("evaluate --conf sift", f"{len(pairs)} pairs", elapsed, len(pairs) / elapsed, "pairs/s"))

        images = posed_images(read_model(root / "sparse"))
        write_raw_matches(Path(tmp) / "gt-feats.h5", Path(tmp) / "gt-matches.h5",
                          ground_truth_matches(root, pairs, images))
        start = time.perf_counter()
        gt = evaluate.main(root / "images", root / "sparse", root / "pairs-test.txt",
                           features=Path(tmp) / "gt-feats.h5", matches=Path(tmp) / "gt-matches.h5")
        elapsed = time.perf_counter() - start
        rows.append(("evaluate from h5 (GT)", f"{len(pairs)} pairs", elapsed, len(pairs) / elapsed, "pairs/s"))

    print(f"\n{'step':<24} {'work':>12} {'seconds':>9} {'rate':>9}")
    for step, work, seconds, rate, unit in rows:
        print(f"{step:<24} {work:>12} {seconds:>9.2f} {rate:>9.2f} {unit}")
    print(f"\nAUC@5/10/20: sift {sift['auc@5']:.1f}/{sift['auc@10']:.1f}/{sift['auc@20']:.1f}, "
          f"ground truth {gt['auc@5']:.1f}/{gt['auc@10']:.1f}/{gt['auc@20']:.1f}")


if __name__ == "__main__":
    main()
