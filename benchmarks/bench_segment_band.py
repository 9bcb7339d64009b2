"""Beyond the paper, in miniature: the epipolar segment and the propagated band against the plain loss.

    python benchmarks/bench_segment_band.py --seeds 3 [--split test|val] [--lr LR] [--output outputs/bench_demo]
        [--diagnostic-pairs 40] [--diagnostic-only]

Rows (pose-supervised SCENES on the demo's new domain, as ``bench_ablations.py`` runs them, and sharing its
folders): clean poses plain and with the segment; poses perturbed by 2° plain, with the segment, with the band
(σ = the 2° of the noise) and with both. Printed: the rows over seeds, and for the noisy rows the share of what
the noise costs (clean − noisy AUC@10) that each option wins back.

Before training, the diagnostic: the base model's pseudo ground truth on the first train pairs of seed 11's
rendering, against the depth-warped true cells: candidate cells per source cell, how often the true cell is among
them, and the share of targets (the on-line argmax) more than one cell from the true match or missing, for each
option, with F from clean poses, from poses perturbed by 2° (the band's σ 2° in both cases), and bootstrapped by
the base with the demo's rules (the band from the RANSAC inliers' residuals, the segment from the pose recovered
with the collection's intrinsics; the pairs the bootstrap accepts).
"""
import argparse
from pathlib import Path

import torch

from scenes_hloc.data.pairs_dataset import PairDataset
from scenes_hloc.io.pairs import parse_pairs, write_pairs
from scenes_hloc.losses import correspondence, epipolar
from scenes_hloc.models import PACKAGED_WEIGHTS
from scenes_hloc.pipelines import demo
from scenes_hloc.training import bootstrap, trainer

ROWS = ("scenes_pose", "scenes_pose_segment", "scenes_pose_noise2deg", "scenes_pose_noise2deg-segment",
        "scenes_pose_noise2deg-band", "scenes_pose_noise2deg-segment-band")
OPTIONS = {"plain": {}, "segment": {"segment": True},
           "band": {"band": "propagated", "pose_sigma_deg": [2.0, 2.0]},
           "both": {"segment": True, "band": "propagated", "pose_sigma_deg": [2.0, 2.0]}}


@torch.no_grad()
def pseudo_ground_truth_errors(collection, pairs, loss_confs, noise_deg=0.0, bootstrap_file=None):
    """{option: (candidate cells per supervised source cell, share of source cells whose true cell is a candidate,
    share of argmax targets > 1 cell from the truth)} of the base model on ``pairs`` of the collection at the demo's
    320×240 (source cells with a depth-warped true cell), F from the poses perturbed by ``noise_deg``, or the
    accepted pairs' bootstrapped F of ``bootstrap_file`` (their pose recovered with the collection's intrinsics)."""
    conf = trainer.load_config({"model": {"conf": "scenes_base", "weights": str(PACKAGED_WEIGHTS / "scenes_base.pt")},
                                "data": {"image_size": list(demo.conf["image_size"]),
                                         "train": [{"collection": str(collection)}]}})
    network = trainer.build_network(conf)[0].eval()
    size = {"model": collection / "sparse", "image_size": demo.conf["image_size"]}
    supervision = None
    if bootstrap_file is not None:
        supervision = PairDataset(collection / "images", pairs, "bootstrap", bootstrap=bootstrap_file, **size)
        pairs = supervision.pairs
    truth_dataset = PairDataset(collection / "images", pairs, "depth", depth_root=collection, pose_noise_deg=noise_deg,
                                seed=demo.conf["seed"], **size)
    totals = {name: [0, 0, 0, 0] for name in loss_confs}  # candidates, truth covered, wrong targets, source cells
    for index in range(len(truth_dataset)):
        batch = torch.utils.data.default_collate([truth_dataset[index]])
        supervised = batch if supervision is None else torch.utils.data.default_collate([supervision[index]])
        data, hw_c = trainer.network_inputs(batch, network.coarse_stride)
        network(data)
        truth = {k: batch[k] for k in ("image0", "image1", "depth0", "depth1", "K0", "K1", "T_0to1")}
        truth.update(hw0_c=hw_c, hw1_c=hw_c)
        correspondence.coarse_ground_truth(truth)
        true_cell = truth["conf_matrix_gt"][0].float().argmax(-1)
        has_truth = truth["conf_matrix_gt"][0].any(-1)
        cell = (batch["image0"].shape[3] / hw_c[1], batch["image0"].shape[2] / hw_c[0])
        for name, loss_conf in loss_confs.items():
            on_line = trainer.candidate_cells(supervised, supervised["F"], hw_c, cell,
                                              {**epipolar.defaults, **loss_conf})
            target, rows = epipolar.epipolar_pseudo_ground_truth(data["conf_matrix"].double(), on_line)
            rows = rows[0] & has_truth
            chosen = target[0].float().argmax(-1)
            off = torch.maximum((chosen % hw_c[1] - true_cell % hw_c[1]).abs(),
                                (chosen // hw_c[1] - true_cell // hw_c[1]).abs())
            covered = on_line[0].gather(1, true_cell[:, None])[:, 0]
            totals[name][0] += on_line[0][has_truth].sum().item()
            totals[name][1] += covered[has_truth].sum().item()
            totals[name][2] += (off[rows] > 1).sum().item() + (has_truth & ~rows).sum().item()
            totals[name][3] += has_truth.sum().item()
    return {name: (c / max(n, 1), 100 * k / max(n, 1), 100 * w / max(n, 1)) for name, (c, k, w, n) in totals.items()}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--split", choices=["test", "val"], default="test")
    parser.add_argument("--output", type=Path, default=Path("outputs/bench_demo"))
    parser.add_argument("--diagnostic-pairs", type=int, default=40)
    parser.add_argument("--lr", type=float, help="of the training rows; default: the demo's")
    parser.add_argument("--diagnostic-only", action="store_true", help="no training rows")
    args = parser.parse_args()
    overrides = {"split": args.split, **({"lr": args.lr} if args.lr is not None else {})}
    settings = {**demo.conf, **overrides}
    drone = demo.render_new_domain(demo.seed_folder(args.output, overrides, settings["seed"]), settings)
    print(f"pseudo ground truth of the base model on {args.diagnostic_pairs} train pairs (seed {settings['seed']}), "
          "against the depth-warped true cell\n\n| poses | option | candidate cells / source cell | true cell a "
          "candidate (%) | target > 1 cell off or none (%) |\n|---|---|---|---|---|")
    pairs = parse_pairs(drone / "pairs-train.txt")[:args.diagnostic_pairs]
    pairs_file = write_pairs(args.output / "segment-band-diagnostic-pairs.txt", pairs)
    bootstrap_file = bootstrap.main(settings["bootstrap"], demo.learned_conf(PACKAGED_WEIGHTS / "scenes_base.pt"),
                                    drone / "images", pairs_file, args.output / "segment-band-diagnostic-bootstrap.h5")
    sources = {"clean": {}, "2° noise": {"noise_deg": 2.0}, "bootstrapped F": {"bootstrap_file": bootstrap_file}}
    for label, source in sources.items():
        for name, (candidates, covered, wrong) in pseudo_ground_truth_errors(drone, pairs, OPTIONS, **source).items():
            print(f"| {label} | {name} | {candidates:.1f} | {covered:.1f} | {wrong:.1f} |")
    if args.diagnostic_only:
        return

    _, summary = demo.run_seeds(args.output, args.seeds, ("base", "bn_adapt", *ROWS), overrides)
    print(f"\nsegment and band on the {args.split} split, {demo.conf['test_pairs']} pairs per seed, {overrides}")
    print(demo.seeds_table(summary))
    means = {row: summary["rows"][row]["auc@10"][0] for row in ROWS}
    cost = means["scenes_pose"] - means["scenes_pose_noise2deg"]
    print(f"\nwhat 2° of pose noise costs: {cost:+.1f} AUC@10 (mean over seeds)")
    for row in ROWS[3:]:
        won = means[row] - means["scenes_pose_noise2deg"]
        share = f"{100 * won / cost:.0f} % of it" if cost > 0 else "no cost to win back"
        print(f"| {row} | {won:+.1f} | {share} |")


if __name__ == "__main__":
    main()
