"""Every available matcher conf on one posed collection: the paper's table plus time per pair.

    python benchmarks/bench_matchers.py --images DIR --model SPARSE --pairs PAIRS
        [--confs sift xfeat ...] [--weights CONF=PATH ...] [--epi-threshold 5e-4] [--device cpu] [--threads N]

Runs ``scenes_hloc.evaluate.main`` once per conf. By default the confs are all of
``scenes_hloc.models.confs`` that can be built here: SIFT always, the peer baselines when the ``peers``
extra is installed, MatchFormer/SCENES confs when their weights file exists (``--weights`` points a
conf at one); the others are listed with the reason they were skipped. Time per pair is the median
over the pairs of matching alone (resizing and the network; not image reading, RANSAC or metrics),
leaving out the first pair, which warms the model up, when there are more.
"""
import argparse
import json
import statistics
import time
from pathlib import Path

import pycolmap
import torch

from scenes_hloc import evaluate
from scenes_hloc.data.prepare import library_versions, recorded_libraries
from scenes_hloc.io import atomic_write
from scenes_hloc.models import confs, get_conf, load_model


def build_error(name, weights, device):
    """Why conf ``name`` (a registry name or a conf dict) cannot run here, or None when it can (builds it once to
    find out)."""
    try:
        load_model(get_conf(name, weights=weights)["model"], device)
    except (ImportError, ValueError, FileNotFoundError, KeyError, RuntimeError) as error:
        return str(error).split(". ")[0]
    return None


class TimedMatching:
    """Stands in for evaluate's match_image_pair and records how long each call took."""

    def __init__(self, match_image_pair, device):
        self.match_image_pair, self.device, self.seconds = match_image_pair, torch.device(device), []

    def __call__(self, *args, **kwargs):
        start = time.perf_counter()
        result = self.match_image_pair(*args, **kwargs)
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        self.seconds.append(time.perf_counter() - start)
        return result

    def per_pair(self):
        timed = self.seconds[1:] if len(self.seconds) > 1 else self.seconds
        return statistics.median(timed)


def run(name, images, model, pairs, weights, device, epi_threshold=5e-4):
    """evaluate.main of conf ``name`` (a registry name or a conf dict) on a posed collection, and its median seconds
    of matching per pair."""
    timer = TimedMatching(evaluate.match_image_pair, device)
    evaluate.match_image_pair = timer
    try:
        results = evaluate.main(images, model, pairs, conf=name, weights=weights, epi_threshold=epi_threshold,
                                device=device)
    finally:
        evaluate.match_image_pair = timer.match_image_pair
    return results, timer.per_pair()


def install_versions():
    """The versions of the libraries a score depends on besides the weights: the same weights on collections rendered
    by two installs have read 1-2 AUC@10 apart (docs/pretraining.md, "The coarse confidence threshold at test time")."""
    return {"torch": torch.__version__, **library_versions(), "pycolmap": pycolmap.__version__}


def made_with(folders):
    """One line naming the library versions each collection in {name: folder} was made with (its libraries.json):
    scores compare across tables only on collections made by the same versions."""
    def versions(folder):
        recorded = recorded_libraries(folder)
        return ", ".join(f"{name} {version}" for name, version in recorded.items()) if recorded else "not recorded"
    return "Collections made with: " + "; ".join(f"{name} {versions(folder)}" for name, folder in folders.items())


def cached_summary(cache, weights, measure, conf=None):
    """The summary JSON in ``cache`` when it was measured with ``weights`` (run with registry ``conf``, where the
    cache's name does not say it) on this install (``install_versions``), else ``measure()``'s, stored there with
    them (so one table never mixes scores of two installs, or of two confs under one name)."""
    identity = {"weights": weights, "versions": install_versions(), **({"conf": conf} if conf else {})}
    if cache.exists():
        cached = json.loads(cache.read_text())
        if all(cached.get(key) == value for key, value in identity.items()):
            return cached
    summary = {**measure(), **identity}
    cache.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(cache) as tmp:
        tmp.write_text(json.dumps(summary, indent=2))
    return summary


def parse_weights(items):
    weights = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or name not in confs or not Path(path).is_file():
            raise SystemExit(f"--weights takes CONF=PATH with CONF one of {', '.join(sorted(confs))} and PATH an "
                             f"existing checkpoint file; got '{item}'")
        weights[name] = path
    return weights


def add_matcher_arguments(parser):
    """The options every matcher benchmark takes: --weights, --device, --threads."""
    parser.add_argument("--weights", nargs="+", default=[], metavar="CONF=PATH")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")


def matcher_setup(args, names):
    """Apply --threads, refuse unknown conf ``names``; returns {conf: weights} from --weights."""
    if args.threads:
        torch.set_num_threads(args.threads)
    unknown = [name for name in names if name not in confs]
    if unknown:
        raise SystemExit(f"Unknown confs {unknown}; available: {', '.join(sorted(confs))}")
    return parse_weights(args.weights)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--images", required=True)
    parser.add_argument("--model", required=True, help="COLMAP model with the poses")
    parser.add_argument("--pairs", required=True)
    parser.add_argument("--confs", nargs="+", default=None, help="default: every conf that builds here")
    parser.add_argument("--epi-threshold", type=float, default=5e-4, help="5e-4 indoor, 1e-4 outdoor")
    add_matcher_arguments(parser)
    args = parser.parse_args()
    weights = matcher_setup(args, args.confs or [])

    rows, skipped = [], []
    for name in args.confs or sorted(confs):
        reason = build_error(name, weights.get(name), args.device)
        if reason is not None:
            skipped.append((name, reason))
            continue
        results, seconds = run(name, args.images, args.model, args.pairs, weights.get(name), args.device,
                               args.epi_threshold)
        matches = statistics.mean(row["n_matches"] for row in results["pairs"])
        rows.append(f"| {name} | {results['auc@5']:.1f} | {results['auc@10']:.1f} | {results['auc@20']:.1f} "
                    f"| {results['precision']:.1f} | {matches:.0f} | {1000 * seconds:.0f} |")

    print(f"\n{args.pairs}: {results['n_pairs'] if rows else 0} pairs, device {args.device}, "
          f"{torch.get_num_threads()} CPU threads\n")
    print("| matcher | AUC@5 | AUC@10 | AUC@20 | P (%) | matches | ms / pair |")
    print("|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    for name, reason in skipped:
        print(f"skipped {name}: {reason}")


if __name__ == "__main__":
    main()
