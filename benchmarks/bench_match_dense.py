"""match_dense's cost beyond the network: one call's wall time against its forwards, per DataLoader worker count.

    python benchmarks/bench_match_dense.py [--conf scenes_aachen] [--pairs 10] [--workers default 0] [--repeats 2]
                                           [--config configs/synth_indoor.yaml] [--threads N]

Renders a collection of the config (640x480) into a temporary folder and runs ``match_dense.main`` on its first
--pairs pairs, fresh each time (model loading included), once per worker count (``default``: match_dense's
own, hloc's min(16, cores)) and repeat. Overhead = wall time / time inside the matcher's forwards - 1:
model loading, image reading, the workers' start and their competition with the forward for the cores, the
quantisation and the h5 writes. Prints the median per row. Compare the wall times across worker counts: workers
that compete with the forward for the cores make the forwards themselves slower, which the overhead hides.
"""
import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch

from scenes_hloc import match_dense
from scenes_hloc.data import synthetic
from scenes_hloc.io.pairs import parse_pairs, write_pairs


class TimedForward:
    """Wraps DenseMatcher.forward and adds up the seconds spent inside it."""

    def __init__(self):
        self.forward, self.seconds = match_dense.DenseMatcher.forward, 0.0

    def __call__(self, module, data):
        start = time.perf_counter()
        result = self.forward(module, data)
        self.seconds += time.perf_counter() - start
        return result


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--conf", default="scenes_aachen", choices=sorted(match_dense.confs))
    parser.add_argument("--pairs", type=int, default=10)
    parser.add_argument("--workers", nargs="+", default=["default", "0"], help="worker counts, or default")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--config", type=Path, default=Path(__file__).parents[1] / "configs/synth_indoor.yaml")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    default = min(16, os.cpu_count() or 1)  # match_dense's choice when num_workers is None

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = synthetic.main(args.config, Path(tmp) / "collection", num_images=48)
        chosen = [pair for split in ("train", "test") for pair in parse_pairs(root / f"pairs-{split}.txt")]
        if len(chosen) < args.pairs:
            raise SystemExit(f"The rendered collection has {len(chosen)} pairs, fewer than --pairs {args.pairs}.")
        pairs = write_pairs(Path(tmp) / "pairs.txt", chosen[:args.pairs])
        for workers in args.workers:
            count = None if workers == "default" else int(workers)
            walls, overheads = [], []
            for repeat in range(args.repeats):
                timer = TimedForward()
                match_dense.DenseMatcher.forward = lambda module, data: timer(module, data)
                try:
                    start = time.perf_counter()
                    match_dense.main(match_dense.confs[args.conf], pairs, root / "images",
                                     export_dir=Path(tmp) / f"out-{workers}-{repeat}", num_workers=count)
                    wall = time.perf_counter() - start
                finally:
                    match_dense.DenseMatcher.forward = timer.forward
                walls.append(wall)
                overheads.append(wall / timer.seconds - 1)
            label = f"default ({default})" if count is None else str(count)
            rows.append((label, statistics.median(walls), statistics.median(overheads)))

    print(f"\nmatch_dense conf {args.conf}, {args.pairs} pairs a call, {torch.get_num_threads()} torch threads, "
          f"median of {args.repeats}\n")
    print("| workers | wall (s) | overhead over the forwards |")
    print("|---|---|---|")
    for label, wall, overhead in rows:
        print(f"| {label} | {wall:.1f} | {100 * overhead:+.1f} % |")


if __name__ == "__main__":
    main()
