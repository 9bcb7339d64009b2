"""``scenes-hloc demo``: the paper's protocol in miniature, with nothing downloaded.

1. render the new domain (synth_drone) with train/test splits, and fresh source-domain data
   (synth_indoor) for the control;
2. evaluate SIFT and the shipped base model (``scenes_base``) on the new domain's test split;
3. SCENES fine-tuning with pose supervision on the train split;
4. SCENES bootstrapping: F from the base model's own matches (no poses), then fine-tuning;
4b. control: the same number of steps on source-domain data with the original losses;
5. a table laid out like the paper's Table 1 (results.json, results.md);
6. before/after match pictures coloured by epipolar error;
7. the hloc-format pipeline with the fine-tuned model: dense matching + pycolmap reconstruction.

The peer baselines are left out to keep within 15 minutes; ``benchmarks/bench_matchers.py`` scores them on
the same test pairs.
"""
import copy
import json
import tempfile
import time
from pathlib import Path

import torch

from .. import logger, match_dense, reconstruction
from ..config import deep_update, resolve_bases
from ..data import synthetic
from ..evaluate import SUMMARY_KEYS, ground_truth
from ..evaluate import main as evaluate
from ..geometry import symmetric_epipolar_distance
from ..io import atomic_write
from ..io.colmap import posed_images, read_model
from ..io.pairs import parse_pairs, write_pairs
from ..matching import match_image_pair, read_image
from ..models import PACKAGED_WEIGHTS, get_conf, load_model
from ..training import bootstrap, trainer
from ..viz import plot_matches

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
ROWS = ("sift", "base", "source_control", "scenes_pose", "scenes_bootstrap")
EPI_THRESHOLD = 5e-4

conf = {
    "image_size": [320, 240],
    "focal": 250.0,
    "num_images": 200,  # new domain: 150 train + 50 test images
    "seed": 11,
    "test_pairs": 80,
    "bootstrap_pairs": 200,  # train pairs whose F the base model estimates
    "steps": 200,  # fine-tuning steps of every adapted row (and of the control)
    "batch_size": 2,
    "lr": 3.0e-5,  # paper: 1e-4 (batch 12); at batch 2 it cost the previous base more than fine-tuning won back (README)
    "loss": {"lambda": 0.5, "coarse_loss": "bce"},
    "bootstrap": {"min_matches": 100, "min_inliers": 20, "ransac_threshold": 1.0},
    # the learned matchers run in fast mode to fit 15 minutes: bf16 (against fp32 it moved single rows'
    # AUC@10 by up to 5 points, the noise of 80 pairs, and every gain over the base held) at a long side of
    # 640, the fine-tuned conf's (the base's own 960 would triple the matching time); README
    "matcher": {"precision": "bf16", "min_long_side": 640},
}

ABLATIONS = {
    "no-argmax": {"argmax": False},
    "lambda0": {"lambda": 0.0},
    "lambda1": {"lambda": 1.0},
    "theta1": {"theta": 1.0},
}


def render(name, output, seed, num_images):
    domain = resolve_bases(CONFIGS / f"{name}.yaml")
    deep_update(domain, {"seed": seed, "num_images": num_images, "image_size": conf["image_size"],
                         "focal": conf["focal"], "overlap_grid_step": 4})
    return synthetic.main(domain, output) if not (output / "sparse").exists() else output


def finetune_config(output, datasets, loss=None, steps=None, lr=None):
    return {
        "seed": conf["seed"], "output": str(output),
        "model": {"conf": "scenes_base", "weights": str(PACKAGED_WEIGHTS / "scenes_base.pt"),
                  "train_pad_num_gt_min": 100},
        "data": {"image_size": conf["image_size"], "train": datasets},
        "loss": {**conf["loss"], **(loss or {})},
        "optim": {"lr": lr or conf["lr"], "weight_decay": 0.01, "batch_size": conf["batch_size"],
                  "steps": steps or conf["steps"], "warmup_steps": 20, "grad_clip": 0.5, "precision": "bf16"},
        "schedule": {"checkpoint_every": 100, "log_every": 10, "eval_every": 0},
    }


def learned_conf(weights):
    """The shipped base's matcher conf with other weights, in the demo's fast mode."""
    return get_conf("scenes_base", weights=str(weights), **conf["matcher"])


def pictures(output, drone, pair, weights):
    """Before/after match pictures of one test pair, green below the precision threshold."""
    images = posed_images(read_model(drone / "sparse"))
    info0, info1 = images[pair[0]], images[pair[1]]
    image0, image1 = (read_image(drone / "images" / name) for name in pair)
    for row, weight in weights.items():
        matcher_conf = learned_conf(weight)
        kpts0, kpts1, _ = match_image_pair(load_model(matcher_conf["model"]), image0, image1,
                                           matcher_conf["preprocessing"])
        E = torch.from_numpy(ground_truth(info0, info1)[2])
        errors = symmetric_epipolar_distance(torch.from_numpy(kpts0).double(), torch.from_numpy(kpts1).double(),
                                             torch.from_numpy(info0["K"]), torch.from_numpy(info1["K"]), E).numpy()
        plot_matches(output / f"matches_{row}.png", image0, image1, kpts0, kpts1, errors, EPI_THRESHOLD, title=row)


def reconstruct(output, drone, pairs, weights):
    """hloc-format dense matching of the test pairs, then pycolmap SfM of the test images (step 7)."""
    conf_dense = copy.deepcopy(match_dense.confs["scenes"])
    conf_dense["model"].update(weights=str(weights), **conf["matcher"])
    sfm = output / "sfm"
    features, matches = match_dense.main(conf_dense, pairs, drone / "images", export_dir=sfm)
    names = sorted({name for pair in parse_pairs(pairs) for name in pair})
    K = next(iter(posed_images(read_model(drone / "sparse")).values()))["K"]
    camera = f"{K[0, 0]},{K[1, 1]},{K[0, 2] + 0.5},{K[1, 2] + 0.5}"  # COLMAP's pixel convention
    model = reconstruction.main(sfm, drone / "images", pairs, features, matches, image_list=names,
                                camera_mode=reconstruction.pycolmap.CameraMode.SINGLE,
                                image_options={"camera_model": "PINHOLE", "camera_params": camera},
                                mapper_options={"ba_refine_focal_length": False, "ba_refine_principal_point": False})
    if model is None:
        summary = {"registered": 0, "images": len(names)}
    else:
        summary = {"registered": model.num_reg_images(), "images": len(names), "points": model.num_points3D(),
                   "reprojection_error_px": model.compute_mean_reprojection_error()}
    print(f"SfM of the {len(names)} test images with the fine-tuned model: {summary}")
    return summary


def table(results):
    """Markdown table like the paper's Table 1, with the gains of the adapted rows over the base."""
    keys = ("auc@5", "auc@10", "auc@20", "precision")
    lines = ["| method | AUC@5 | AUC@10 | AUC@20 | P (%) |", "|---|---|---|---|---|"]
    for row, values in results.items():
        lines.append(f"| {row} | " + " | ".join(f"{values[k]:.1f}" for k in keys) + " |")
        if row.startswith("scenes") and "base" in results:
            lines.append("| +x | " + " | ".join(f"{values[k] - results['base'][k]:+.1f}" for k in keys) + " |")
    return "\n".join(lines)


def main(output=None, ablation=None, steps=None, lr=None):
    """Run the demo into ``output`` (default: a fresh temporary folder); returns the results dict.

    ``steps`` and ``lr`` replace conf's for every fine-tuning run (the adapted rows and the control)."""
    start = time.perf_counter()
    output = Path(output) if output is not None else Path(tempfile.mkdtemp(prefix="scenes-demo-"))
    output.mkdir(parents=True, exist_ok=True)
    logger.info("Demo output in %s", output)
    if ablation is not None and ablation not in ABLATIONS:
        raise ValueError(f"Unknown ablation '{ablation}'; available: {', '.join(ABLATIONS)}")
    base_weights = PACKAGED_WEIGHTS / "scenes_base.pt"
    if not base_weights.exists():
        raise FileNotFoundError(f"The shipped base model {base_weights} is missing; reinstall the package or "
                                "re-create it with `scenes-hloc finetune --config configs/pretrain_scenes_base.yaml`.")

    # 1. data: the new domain, and source-domain pairs for the control
    drone = render("synth_drone", output / "data" / "drone", conf["seed"], conf["num_images"])
    indoor = render("synth_indoor", output / "data" / "indoor", conf["seed"], conf["num_images"])
    test_pairs = output / "pairs-test.txt"
    write_pairs(test_pairs, parse_pairs(drone / "pairs-test.txt")[:conf["test_pairs"]])
    bootstrap_pairs = output / "pairs-bootstrap.txt"
    train_pairs = parse_pairs(drone / "pairs-train.txt")  # in trajectory order: take them evenly spaced
    write_pairs(bootstrap_pairs, train_pairs[::max(1, len(train_pairs) // conf["bootstrap_pairs"])][:conf["bootstrap_pairs"]])

    def lap(step):
        logger.info("Demo: %s (%.1f min)", step, (time.perf_counter() - start) / 60)

    def run_eval(name, weights=None):
        results = evaluate(drone / "images", drone / "sparse", test_pairs,
                           conf=learned_conf(weights) if weights is not None else "sift",
                           epi_threshold=EPI_THRESHOLD, output=output / "eval" / f"{name}.json")
        lap(f"{name} evaluated")
        return {k: results[k] for k in SUMMARY_KEYS}

    results = {}
    # 2. baselines
    results["sift"] = run_eval("sift")
    results["base"] = run_eval("base", base_weights)

    # 3. pose-supervised SCENES
    pose_run = output / "runs" / "scenes_pose"
    pose_weights = trainer.main(finetune_config(pose_run, [{"collection": str(drone), "supervision": "pose"}],
                                                steps=steps, lr=lr), resume=True)
    results["scenes_pose"] = run_eval("scenes_pose", pose_weights)

    # 4. bootstrapped SCENES: F from the base model's matches on the train pairs
    supervision = bootstrap.main(conf["bootstrap"], learned_conf(base_weights),
                                 drone / "images", bootstrap_pairs, output / "bootstrap.h5")
    lap("bootstrap supervision")
    boot_run = output / "runs" / "scenes_bootstrap"
    boot_data = {"collection": str(drone), "supervision": "bootstrap", "pairs": str(bootstrap_pairs.resolve()),
                 "bootstrap": str(supervision.resolve())}
    boot_weights = trainer.main(finetune_config(boot_run, [boot_data], steps=steps, lr=lr), resume=True)
    results["scenes_bootstrap"] = run_eval("scenes_bootstrap", boot_weights)

    # 4b. control: as many steps of source-domain training with the original losses
    control_run = output / "runs" / "source_control"
    control_weights = trainer.main(finetune_config(control_run, [{"collection": str(indoor), "supervision": "depth"}],
                                                   loss={}, steps=steps, lr=lr), resume=True)
    results["source_control"] = run_eval("source_control", control_weights)

    if ablation is not None:
        ablation_run = output / "runs" / f"scenes_pose_{ablation}"
        ablation_weights = trainer.main(finetune_config(ablation_run, [{"collection": str(drone), "supervision": "pose"}],
                                                        loss=ABLATIONS[ablation], steps=steps, lr=lr), resume=True)
        results[f"scenes_pose_{ablation}"] = run_eval(f"scenes_pose_{ablation}", ablation_weights)

    # 5. tables
    ordered = {row: results[row] for row in (*ROWS, *(r for r in results if r not in ROWS))}
    with atomic_write(output / "results.json") as tmp:
        tmp.write_text(json.dumps(ordered, indent=1))
    markdown = table(ordered)
    with atomic_write(output / "results.md") as tmp:
        tmp.write_text(f"# SCENES demo: new domain synth_drone, {results['base']['n_pairs']} test pairs\n\n"
                       f"{markdown}\n")
    print(markdown)

    # 6. pictures of the first test pair
    pair = parse_pairs(test_pairs)[0]
    pictures(output, drone, pair, {"base": base_weights, "scenes_pose": pose_weights,
                                   "scenes_bootstrap": boot_weights})
    # 7. the hloc pipeline with the pose-supervised model
    sfm = reconstruct(output, drone, test_pairs, pose_weights)
    with atomic_write(output / "sfm.json") as tmp:
        tmp.write_text(json.dumps(sfm, indent=1))
    logger.info("Demo finished in %.1f min; results in %s", (time.perf_counter() - start) / 60, output)
    return ordered
