"""Training step time: one SCENES step (forward, backward, AdamW) and one BatchNorm-only step, as the trainer
runs them, per matcher conf, input size and precision.

    python benchmarks/bench_training.py [--confs scenes_base matchformer_lite_la] [--sizes 320x240 640x480]
        [--precisions bf16 fp32] [--batch-size 2] [--steps 5] [--threads 2] [--profile]

The batch is a pose-supervised pair as ``PairDataset`` makes it: scikit-image's 'camera' picture and a copy
seen from a camera moved sideways (a fronto-parallel plane: the image shifts by (20, 12) px at 640×480), with
its true F. Weights: the conf's own where it has them, else the architecture's initialisation (time does not
depend on them). Prints the median of ``--steps`` timed steps after one warm-up. 'bf16' is autocast only
where bf16 is native (``bf16_is_native``): elsewhere it would be fp32 again, so it is left out.
"""
import argparse
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from scenes_hloc.data.pairs_dataset import PairDataset
from scenes_hloc.io.colmap import write_posed_model
from scenes_hloc.memory import apply_configured_policy
from scenes_hloc.models import get_conf, is_sparse_trainable
from scenes_hloc.models.wrapper import autocast, bf16_is_native
from scenes_hloc.training import trainer

SHIFT = (20, 12)  # px at 640x480


def write_pair(folder):
    """The camera picture and its shifted view as a posed collection (images/, sparse/); returns the pair."""
    from skimage import data

    picture = cv2.resize(data.camera(), (700, 700), interpolation=cv2.INTER_LINEAR)
    (folder / "images").mkdir(parents=True)
    cv2.imwrite(str(folder / "images" / "a.png"), picture[40:520, 0:640])
    cv2.imwrite(str(folder / "images" / "b.png"), picture[40 + SHIFT[1]:520 + SHIFT[1], SHIFT[0]:640 + SHIFT[0]])
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    depth = 5.0  # the plane's: the view moved by -shift·depth/f
    t1 = -np.array([SHIFT[0], SHIFT[1], 0.0]) * depth / 500.0
    write_posed_model(folder / "sparse", ["a.png", "b.png"], [K, K], [np.eye(3)] * 2, [np.zeros(3), t1],
                      [(640, 480)] * 2)
    return [("a.png", "b.png")]


def step_times(conf_name, size, precision, batch_size, steps, collection, pairs, profile=False):
    """(SCENES step median s, BatchNorm-only step median s or None for a sparse matcher) on the CPU."""
    weights = get_conf(conf_name)["model"].get("weights")
    conf = trainer.load_config({"model": {"conf": conf_name, "weights": str(weights) if weights else None},
                                "data": {"image_size": list(size), "train": [{"collection": str(collection)}]}})
    network = trainer.build_network(conf)[0].train()
    sparse = is_sparse_trainable(conf_name)  # RGB inputs, and no BatchNorm statistics to re-estimate
    dataset = PairDataset(collection / "images", pairs * batch_size, "pose", model=collection / "sparse",
                          image_size=list(size), grayscale=not sparse)
    batch = torch.utils.data.default_collate([dataset[i] for i in range(batch_size)])
    for key in trainer.FLOAT64_KEYS:
        batch[key] = batch[key].float()
    context = autocast(precision, "cpu")
    optimizer = torch.optim.AdamW(network.parameters(), lr=1e-6)

    def scenes_step():
        loss, _ = trainer.training_loss(network, batch, conf["loss"], context)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    def batchnorm_step():
        trainer.batchnorm_step(network, batch, context, 1)

    medians = []
    for step in (scenes_step,) if sparse else (scenes_step, batchnorm_step):
        step()  # warm-up
        times = []
        for _ in range(steps):
            tic = time.perf_counter()
            step()
            times.append(time.perf_counter() - tic)
        medians.append(statistics.median(times))
    if profile:
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            scenes_step()
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))
    return medians if not sparse else medians + [None]


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--confs", nargs="+", default=["scenes_base", "matchformer_lite_la"])
    parser.add_argument("--sizes", nargs="+", default=["320x240", "640x480"])
    parser.add_argument("--precisions", nargs="+", choices=["bf16", "fp32"], default=["bf16", "fp32"])
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--profile", action="store_true", help="print the top operators of one SCENES step")
    args = parser.parse_args()
    policy = apply_configured_policy()  # as the trainer does, before anything large is allocated
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    native = bf16_is_native("cpu")
    precisions = [p for p in args.precisions if p == "fp32" or native]
    print(f"CPU, {args.threads} threads, batch {args.batch_size}, median of {args.steps} steps; bf16 native: {native}; "
          f"memory policy {policy}")
    print("\n| conf | input | precision | SCENES step (s) | BatchNorm-only step (s) |\n|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        collection = Path(tmp)
        pairs = write_pair(collection)
        for conf_name in args.confs:
            for size in args.sizes:
                width, height = (int(x) for x in size.split("x"))
                for precision in precisions:
                    scenes, batchnorm = step_times(conf_name, (width, height), precision, args.batch_size,
                                                   args.steps, collection, pairs, args.profile)
                    batchnorm = "n/a" if batchnorm is None else f"{batchnorm:.2f}"
                    print(f"| {conf_name} | {size} | {precision} | {scenes:.2f} | {batchnorm} |", flush=True)


if __name__ == "__main__":
    main()
