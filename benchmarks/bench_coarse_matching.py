"""Seconds of the default's coarse matching (dual-softmax, mutual nearest neighbours) per pair, by image size and
row-block size, beside its whole forward.

    python benchmarks/bench_coarse_matching.py [--pair IMAGE0 IMAGE1] [--sizes 640x480 1024x768]
                                               [--block-mib 2 16 64] [--repeats 3] [--threads N]

The pair: ``--pair``'s two images, or bench_matchformer's test pair (scikit-image's camera picture and a copy shifted
by 20 x 12 px: nearly the same image, so most cells are match candidates), resized to each size; the descriptors: the shipped
default `scenes` (XFeat-LoFTR). Columns: the matches only (config ``conf_matrix`` off, as
the hloc matcher runs it: a first pass over row blocks for the softmax normalisers, a second over the match
candidates only, nothing [L, S] held), the same with the whole confidence matrix written (the LoFTR contract's
conf_matrix, as the parity tests read it: the second pass over every block), the share of rows and of columns that
are candidates, and the network's whole forward as the matcher runs it. Best of ``--repeats`` after one warm-up.
"""
import argparse
import time
from pathlib import Path

import cv2
import torch
import torch.nn.functional as F

from bench_matchformer import test_pair
from scenes_hloc.models import coarse_matching, get_conf, load_model
from scenes_hloc.models.coarse_matching import CoarseMatching, dual_softmax_normalisers, match_candidates

def grey_pair(paths):
    """[1, 1, H, W] float images in [0, 1]: ``paths``' two images, or bench_matchformer's shifted picture pair."""
    if not paths:
        return test_pair(torch.device("cpu"))
    images = [cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) for path in paths]
    unread = [str(path) for path, image in zip(paths, images) if image is None]
    if unread:
        raise SystemExit(f"--pair: cannot read {', '.join(unread)} as an image")
    return [torch.from_numpy(image).float()[None, None] / 255 for image in images]


def resized(image, width, height):
    """``image`` [1, 1, h, w] brought to [1, 1, height, width] (area filter down, bilinear up)."""
    down = width < image.shape[-1]
    return F.interpolate(image, size=(height, width), mode="area" if down else "bilinear",
                         align_corners=None if down else False)


def best_seconds(fn, repeats):
    fn()
    seconds = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        seconds.append(time.perf_counter() - start)
    return min(seconds)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pair", nargs=2, type=Path, default=None, metavar="IMAGE")
    parser.add_argument("--sizes", nargs="+", default=["640x480", "1024x768"], help="WxH image sizes, multiples of 32")
    parser.add_argument("--block-mib", nargs="+", type=float, default=[2, 16, 64])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    pair = grey_pair(args.pair)
    network = load_model(get_conf("scenes")["model"]).net
    matches_only = network.coarse_matching
    with_matrix = CoarseMatching({**matches_only.config, "conf_matrix": True}).eval()
    with_matrix.load_state_dict(matches_only.state_dict())
    default_block = coarse_matching.BLOCK_BYTES

    print("| size | cells | row block (MiB) | matches only (s) | with conf_matrix (s) | candidate rows / columns "
          "| whole forward (s) |")
    print("|---|---|---|---|---|---|---|")
    for size in args.sizes:
        width, height = (int(v) for v in size.split("x"))
        image0, image1 = (resized(image, width, height) for image in pair)
        captured = {}
        with torch.inference_mode():
            original = network.coarse_matching.forward  # the features coarse matching sees, captured on the way

            def capture(f0, f1, batch, *masks):
                captured.update(f0=f0, f1=f1, batch=batch)
                return original(f0, f1, batch, *masks)
            network.coarse_matching.forward = capture
            try:
                network({"image0": image0, "image1": image1})
            finally:
                network.coarse_matching.forward = original
            f0, f1 = captured["f0"], captured["f1"]
            grid = {key: captured["batch"][key] for key in ("hw0_i", "hw0_c", "hw1_c")}
            scaled = f0.float() * matches_only.similarity_scale(f0.shape[-1])
            rows, columns = match_candidates(dual_softmax_normalisers(scaled, f1.float(), None),
                                             matches_only.config["thr"])
            forward = best_seconds(lambda: network({"image0": image0, "image1": image1}), args.repeats)
            for mib in args.block_mib:
                coarse_matching.BLOCK_BYTES = int(mib * 2 ** 20)
                only, whole = (best_seconds(lambda: matcher(f0, f1, dict(grid)), args.repeats)
                               for matcher in (matches_only, with_matrix))
                print(f"| {size} | {f0.shape[1]} | {mib:g} | {only:.3f} | {whole:.3f} | "
                      f"{rows.float().mean():.2f} / {columns.float().mean():.2f} | {forward:.3f} |")
            coarse_matching.BLOCK_BYTES = default_block


if __name__ == "__main__":
    main()
