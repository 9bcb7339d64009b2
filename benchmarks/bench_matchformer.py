"""Speed of the MatchFormer variants on one 640x480 pair: exact (fp32) and fast (bf16) mode.

    python benchmarks/bench_matchformer.py [--device cpu] [--threads 2] [--variants lite_la large_la]
        [--weights-dir DIR] [--runs 3] [--profile]

Prints per variant and mode: parameters, forward FLOPs (torch.utils.flop_counter), median time of
``--runs`` timed runs after one warm-up, achieved GFLOP/s against a matmul peak measured here (fp32 and
bf16), peak memory (CUDA: peak allocated; CPU: growth of the peak RSS during one forward, so memory
the allocator already holds is not counted), and how many exact-mode matches the fast mode
reproduces within 1 px. torch's flop counter does not count the CPU flash-attention kernel, so SEA
FLOPs (and GFLOP/s) are underestimates.

Weights: the official files from ``--weights-dir`` when present, else fill rule B of the parity tests;
``mini_la`` (the package's own variant) uses the shipped, trained ``scenes_base`` weights
(tests/matchformer_fill.py; needs shared/parity beside the repo). Under rule B almost no match passes
the 0.2 threshold at this size, so agreement is measured on all mutual nearest neighbours (threshold 0)
unless official weights are used.
"""
import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

from scenes_hloc.memory import apply_configured_policy
from scenes_hloc.models import PACKAGED_WEIGHTS, default_device
from scenes_hloc.models.matchformer import VARIANTS, Matcher
from scenes_hloc.models.wrapper import bf16_is_native

REPO = Path(__file__).resolve().parents[1]
HEIGHT, WIDTH = 480, 640


def synchronize(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def test_pair(device):
    """scikit-image's bundled 'camera' picture at 640x480 and a copy shifted by (20, 12) px."""
    from skimage import data

    camera = torch.from_numpy(data.camera()).float()[None, None] / 255
    big = F.interpolate(camera, size=(WIDTH + 40, WIDTH + 40), mode="bilinear", align_corners=False)
    image0 = big[..., 40:40 + HEIGHT, 0:WIDTH]
    image1 = big[..., 52:52 + HEIGHT, 20:20 + WIDTH]
    return image0.contiguous().to(device), image1.contiguous().to(device)


def matmul_peak(device, dtype, size=4096, runs=3):
    a = torch.randn(size, size, device=device).to(dtype)
    times = []
    for _ in range(runs + 1):
        synchronize(device)
        start = time.perf_counter()
        a @ a
        synchronize(device)
        times.append(time.perf_counter() - start)
    return 2 * size ** 3 / statistics.median(times[1:]) / 1e9


def reset_peak_memory(device):
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        return torch.cuda.memory_allocated(device)
    Path("/proc/self/clear_refs").write_text("5")  # resets VmHWM to the current RSS
    return proc_status_kib("VmRSS") * 1024


def peak_memory(device, baseline):
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) - baseline
    return proc_status_kib("VmHWM") * 1024 - baseline


def proc_status_kib(field):
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise KeyError(field)


def rule_b_state_dict(manifest_name):
    """Fill rule B weights of the parity tests (official key layout, with ``matcher.``)."""
    sys.path.insert(0, str(REPO / "tests"))
    from matchformer_fill import rule_b_state_dict as fill

    return fill(manifest_name)


def weights_file(file_name, weights_dir, scratch, rule_b_payload):
    """(path, kind): the official file from ``weights_dir`` if there, else ``rule_b_payload()`` saved."""
    if weights_dir is not None:
        path = Path(weights_dir) / file_name
        if path.is_file():
            return path, "official"
    path = Path(scratch) / f"{Path(file_name).stem}.ruleB.ckpt"
    torch.save(rule_b_payload(), path)
    return path, "rule B"


def agreement(exact, fast, tolerance=1.0):
    """Share of exact-mode matches that fast mode has too, both points within ``tolerance`` px."""
    if len(exact["scores"]) == 0:
        return float("nan")
    if len(fast["scores"]) == 0:
        return 0.0
    a = torch.cat([exact["keypoints0"], exact["keypoints1"]], 1).float()
    b = torch.cat([fast["keypoints0"], fast["keypoints1"]], 1).float()
    distance = torch.cdist(a[:, None, :2], b[None, :, :2].expand(len(a), -1, -1), p=float("inf"))[:, 0]
    distance = torch.maximum(distance, torch.cdist(a[:, None, 2:], b[None, :, 2:].expand(len(a), -1, -1),
                                                   p=float("inf"))[:, 0])
    return float((distance.min(1).values <= tolerance).float().mean())


def time_forward(matcher, pair, device, runs):
    data = {"image0": pair[0], "image1": pair[1]}
    matcher(data)  # warm-up
    times = []
    for _ in range(runs):
        synchronize(device)
        start = time.perf_counter()
        out = matcher(data)
        synchronize(device)
        times.append(time.perf_counter() - start)
    baseline = reset_peak_memory(device)
    matcher(data)
    return statistics.median(times), peak_memory(device, baseline), out


def count_flops(matcher, pair):
    with FlopCounterMode(display=False) as counter:
        matcher({"image0": pair[0], "image1": pair[1]})
    return counter.get_total_flops()


def common_arguments(parser):
    """Options shared by the matcher benchmarks."""
    parser.add_argument("--device", default=None, help="cpu / cuda (default: cuda if available)")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads (CPU)")
    parser.add_argument("--weights-dir", default=None, help="folder with the official .ckpt files")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--profile", action="store_true", help="print a torch.profiler table per run")
    return parser


def start_report(args):
    """Device set-up and table header; returns (device, pair, matmul peaks)."""
    policy = apply_configured_policy()  # as load_model does, before anything large is allocated
    device = default_device(args.device)
    torch.set_num_threads(args.threads)
    pair = test_pair(device)
    peaks = {"fp32": matmul_peak(device, torch.float32)}
    if bf16_is_native(device.type):
        peaks["bf16"] = matmul_peak(device, torch.bfloat16)
        fast = f"bf16 {peaks['bf16']:.0f} GFLOP/s"
    else:  # emulated bf16 would take minutes to measure, and the fast mode runs in fp32 here anyway
        peaks["bf16"] = peaks["fp32"]
        fast = "bf16 not native (fast mode = fp32)"
    print(f"device {device} ({torch.get_num_threads()} threads), torch {torch.__version__}, pair {WIDTH}x{HEIGHT}; "
          f"matmul peak fp32 {peaks['fp32']:.0f} GFLOP/s, {fast}; memory policy {policy}")
    print(f"{'variant':<12} {'weights':<8} {'mode':<5} {'params':>11} {'GFLOP':>7} {'time s':>7} "
          f"{'GFLOP/s':>8} {'% peak':>7} {'+mem MiB':>9} {'matches':>8} {'agree':>6}")
    return device, pair, peaks


def threshold_argument(parser):
    """``--match-thresholds``, for the benchmarks whose rule-B rows need a second threshold (see ``thresholds``)."""
    parser.add_argument("--match-thresholds", type=float, nargs="+", default=None,
                        help="coarse thresholds (default: 0.2 with official weights, 0.2 and 0 under rule B)")
    return parser


def thresholds(args, kind):
    """The coarse thresholds to time: the requested ones, else 0.2 (the official timings' setting) and, under
    rule B, where almost no match passes 0.2, also 0 (every mutual nearest neighbour refined)."""
    return args.match_thresholds or ([0.2] if kind == "official" else [0.2, 0.0])


def report_modes(variant, kind, build, pair, device, peaks, args):
    """One table row per mode (exact fp32, fast bf16) of ``build(precision)`` -> matcher; returns
    {mode: output}."""
    outputs = {}
    for mode in ("fp32", "bf16"):
        matcher = build(mode).to(device)
        params = sum(p.numel() for p in matcher.parameters())
        flops = count_flops(matcher, pair)
        seconds, memory, outputs[mode] = time_forward(matcher, pair, device, args.runs)
        agree = agreement(outputs["fp32"], outputs[mode]) if mode == "bf16" else 1.0
        rate = flops / seconds / 1e9
        print(f"{variant:<12} {kind:<8} {'exact' if mode == 'fp32' else 'fast':<5} {params:>11,} "
              f"{flops / 1e9:>7.1f} {seconds:>7.3f} {rate:>8.1f} {100 * rate / peaks[mode]:>6.1f}% "
              f"{memory / 2 ** 20:>9.0f} {len(outputs[mode]['scores']):>8} {100 * agree:>5.1f}%", flush=True)
        if args.profile:
            with torch.profiler.profile() as profiler:
                matcher({"image0": pair[0], "image1": pair[1]})
            print(profiler.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))
    return outputs


def main(argv=None):
    parser = common_arguments(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    args = parser.parse_args(argv)
    device, pair, peaks = start_report(args)
    with tempfile.TemporaryDirectory() as scratch:
        for variant in args.variants:
            if VARIANTS[variant]["file"] is None:
                path, kind = PACKAGED_WEIGHTS / "scenes_base.pt", "trained here"
            else:
                path, kind = weights_file(VARIANTS[variant]["file"], args.weights_dir, scratch,
                                          lambda: rule_b_state_dict(f"matchformer_{variant}"))
            threshold = 0.0 if kind == "rule B" else 0.2
            report_modes(variant, kind, lambda mode: Matcher({"variant": variant, "weights": str(path), "precision": mode,
                                                              "match_threshold": threshold}),
                         pair, device, peaks, args)


if __name__ == "__main__":
    main()
