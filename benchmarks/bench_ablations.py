"""The paper's ablations (its Table 3) in miniature: pose-supervised SCENES on the demo's new domain with
one change each, over seeds, beside the paper's findings.

    python benchmarks/bench_ablations.py --seeds 3 [--split test|val] [--lr LR] [--output outputs/bench_ablations]

Rows: the base, the BatchNorm-only control, SCENES as the demo runs it, and λ = 0 (no fine loss), λ = 1
(no coarse loss), θ = 1 and θ = 3√2 (on-line radius), no argmax (the whole line is the target), poses
perturbed by 1° and 2° (rotation and translation direction). Each seed's runs resume from its folder.
"""
import argparse
from pathlib import Path

from scenes_hloc.pipelines import demo

FINDINGS = {  # the paper's Table 3 (MatchFormer-lite on EuRoC-MAV): AUC@10 23.5 with both losses
    "scenes_pose_lambda0": "w/o fine loss: many approximate matches, AUC@10 15.2",
    "scenes_pose_lambda1": "w/o coarse loss: fewer, purer matches (P 69.9), AUC@10 20.7",
    "scenes_pose_theta1": "not in the paper",
    "scenes_pose_theta3sqrt2": "San Francisco: slightly lower, still above the base",
    "scenes_pose_no-argmax": "diverges: AUC 0 / 0 / 0, P 0",
    "scenes_pose_noise1deg": "AUC@10 20.2 (of the gain 11.9 over the base, 8.6 kept)",
    "scenes_pose_noise2deg": "AUC@10 14.7: about a quarter of the gain kept",
}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--split", choices=["test", "val"], default="test")
    parser.add_argument("--output", type=Path, default=Path("outputs/bench_ablations"))
    parser.add_argument("--lr", type=float, help="default: the demo's")
    args = parser.parse_args()
    rows = ("base", "bn_adapt", "scenes_pose", *FINDINGS)
    overrides = {"split": args.split, **({"lr": args.lr} if args.lr is not None else {})}
    _, summary = demo.run_seeds(args.output, args.seeds, rows, overrides)
    print(f"ablations on the {args.split} split, {demo.conf['test_pairs']} pairs per seed, {overrides}")
    print(demo.seeds_table(summary))
    print("\n| variant | AUC@10 gain over base | paper |\n|---|---|---|")
    for row, finding in FINDINGS.items():
        gain = summary["gains"][row]["base"]["auc@10"]
        print(f"| {row} | {gain[0]:+.1f} ± {gain[1]:.1f} | {finding} |")


if __name__ == "__main__":
    main()
