"""``scenes-hloc demo``: the product in minutes: a folder of unposed images in, a better matcher out.

1. render a new place the package makes itself (no downloads): the demo's hall (``synth_drone``) along three
   camera trajectories; the first trajectory's images are copied into a plain folder (no poses, no depth): the
   user's photographs;
2. ``adapt`` the package's default matcher to that folder, as ``scenes-hloc adapt`` does (pairs by retrieval, F
   bootstrapped from the base's own matches, the BatchNorm-only control, SCENES fine-tuning with the guard, its
   report and pictures), with fewer steps than the command's default, trained on the whole images at a long side
   of 480 (not on windows);
3. match posed pairs of another trajectory of the same place (new views: ``test``, or ``val`` to choose settings)
   through hloc's ``match_dense`` with the base, the BatchNorm-only control and the adapted model, score their
   relative poses (the poses serve only this table) and reconstruct those images with pycolmap;
4. print the before/after table with the adapted model's gains over the base and over the control, and write
   ``results.json`` / ``results.md`` and pictures of one pair's matches, coloured by their true epipolar error.

The learned matcher matches at a long side of ``match_long_side`` here (640, the renders' size), not at its conf's
(1024 for today's default), to keep the time. ``scenes-hloc demo --paper`` is the paper's protocol in miniature
(``pipelines/demo.py``): every row and ablation, about an hour on a 2-core CPU.
"""
import contextlib
import copy
import json
import tempfile
import time
from pathlib import Path

import torch

from .. import config as config_io
from .. import evaluate, logger, match_dense, models, reconstruction
from ..config import resolve_bases
from ..data import synthetic
from ..evaluate import SUMMARY_KEYS, ground_truth
from ..geometry import symmetric_epipolar_distance
from ..io import atomic_write
from ..io.colmap import posed_images, read_model
from ..io.h5 import read_matched_keypoints
from ..io.pairs import parse_pairs, write_pairs
from ..matching import read_image
from ..viz import plot_matches
from . import adapt
from .demo import CONFIGS, evenly_spaced

ROWS = ("base", "bn_only", "adapted")  # the before/after table; the gains are the adapted row's over the others
GAIN_KEYS = ("auc@5", "auc@10", "auc@20", "precision")
EPI_THRESHOLD = 5e-4

conf = {
    "domain": "synth_drone",  # configs/<domain>.yaml: the hall of the paper's demo
    "seed": 11,  # the place (room, trajectories, sensor noise) and the training
    "image_size": [640, 480],
    "focal": 500.0,
    # sizes for about ten minutes on a 2-core CPU, estimated from adapt's measured steps (docs/demo.md)
    "images": 32,  # the user's folder: the first trajectory's frames
    "eval_images": 24,  # frames of each other trajectory (test, val)
    "split": "test",  # the trajectory the table scores: 'test', or 'val' to choose settings
    "eval_pairs": 24,  # its posed pairs, evenly spaced along it
    "match_long_side": 640,  # every learned-matcher match of the demo (the conf's own run size: None)
    # scenes-hloc adapt's defaults, with fewer steps on the whole images at a long side of 480: there the adapted
    # row was above the base and BatchNorm-only on each validation seed, at 320 on one of three, on windows of 320
    # at 640 on two of three (docs/demo.md)
    "adapt": config_io.merge(adapt.confs["default"], {"train": {"steps": 100, "eval_every": 50, "long_side": 480,
                                                                "crop": None}}),
    "report": True,  # pictures and SfM (benchmarks that only need the table skip them)
}


@contextlib.contextmanager
def run_size(conf_name, long_side):
    """The registry conf ``conf_name`` matching at ``long_side`` while the block runs (None: unchanged): larger
    images are resized to it, and a learned matcher that upsamples smaller ones upsamples to it."""
    registry = models.confs[conf_name]
    saved = copy.deepcopy(registry)
    if long_side is not None:
        registry["preprocessing"]["resize_max"] = long_side
        if "min_long_side" in registry["model"]:
            registry["model"]["min_long_side"] = long_side
    try:
        yield
    finally:
        registry.clear()
        registry.update(saved)


def render_place(output, settings):
    """The hall of ``settings['seed']`` with its three trajectories: (collection, {split: image names})."""
    domain = resolve_bases(CONFIGS / f"{settings['domain']}.yaml")
    count = settings["images"] + 2 * settings["eval_images"]
    fraction = settings["eval_images"] / count
    config_io.deep_update(domain, {"seed": settings["seed"], "image_size": settings["image_size"],
                                   "focal": settings["focal"], "num_images": count, "test_fraction": fraction,
                                   "val_fraction": fraction, "overlap_grid_step": 4})
    collection = synthetic.main(domain, Path(output) / "data" / "place")
    names = sorted(posed_images(read_model(collection / "sparse")))  # train, then test, then val frames
    first, second = settings["images"], settings["images"] + settings["eval_images"]
    return collection, {"train": names[:first], "test": names[first:second], "val": names[second:]}


def user_folder(collection, names, folder):
    """The images alone in a plain folder, as a user's photographs (copied once)."""
    if not folder.exists():
        staging = folder.with_name(folder.name + ".tmp")
        staging.mkdir(parents=True, exist_ok=True)
        for name in names:
            (staging / name).write_bytes((collection / "images" / name).read_bytes())
        staging.rename(folder)
    return folder


def score_row(row, conf_name, weights, collection, pairs, names, output, report):
    """``match_dense`` of the posed pairs with one row's weights, their relative poses from the hloc files and,
    with ``report``, a pycolmap reconstruction of their images: {pose summary..., "sfm": {...}}."""
    folder = output / "rows" / row
    scores = folder / "pose.json"
    # pairs already in the files are skipped, so a rerun matches nothing again
    features, matches = match_dense.main(adapt.dense_conf(conf_name, weights), pairs, collection / "images",
                                         features=folder / "features.h5", matches=folder / "matches.h5")
    pose = json.loads(scores.read_text()) if scores.exists() else evaluate.main(
        collection / "images", collection / "sparse", pairs, features=features, matches=matches,
        epi_threshold=EPI_THRESHOLD, output=scores)
    result = {k: pose[k] for k in SUMMARY_KEYS}
    if report:
        def reconstruct():
            model = reconstruction.main(folder / "sfm", collection / "images", pairs, features, matches,
                                        image_list=names, camera_mode=reconstruction.pycolmap.CameraMode.AUTO,
                                        mapper_options={"num_threads": 1})
            if model is None:
                return {"images": len(names), "registered": 0, "points": 0, "reprojection_error_px": None}
            return {"images": len(names), "registered": model.num_reg_images(), "points": model.num_points3D(),
                    "reprojection_error_px": model.compute_mean_reprojection_error()}
        result["sfm"] = adapt.cached(folder / "sfm.json", reconstruct)
    return result


def pictures(output, collection, pair, folders):
    """One pair's matches (from each row's match_dense files), green where the squared symmetric epipolar
    distance to the true poses is below the precision threshold."""
    images = posed_images(read_model(collection / "sparse"))
    info0, info1 = images[pair[0]], images[pair[1]]
    image0, image1 = (read_image(collection / "images" / name) for name in pair)
    E = torch.from_numpy(ground_truth(info0, info1)[2])
    for row, folder in folders.items():
        kpts0, kpts1, _ = read_matched_keypoints(folder / "features.h5", folder / "matches.h5", *pair)
        errors = symmetric_epipolar_distance(torch.from_numpy(kpts0).double(), torch.from_numpy(kpts1).double(),
                                             torch.from_numpy(info0["K"]), torch.from_numpy(info1["K"]), E).numpy()
        plot_matches(output / f"matches_{row}.png", image0, image1, kpts0, kpts1, errors, EPI_THRESHOLD,
                     title=f"{row}: {pair[0]} {pair[1]}")


def gains(rows):
    """{reference: {key: adapted - reference}} over the base and the BatchNorm-only control."""
    return {reference: {k: rows["adapted"][k] - rows[reference][k] for k in GAIN_KEYS}
            for reference in ("base", "bn_only") if reference in rows}


def table(rows, row_gains):
    """Markdown: the before/after rows, then the adapted model's gains."""
    with_sfm = all("sfm" in values for values in rows.values())
    head = "| model | AUC@5 | AUC@10 | AUC@20 | P (%) |" + (" SfM registered | points |" if with_sfm else "")
    lines = [head, "|---|---|---|---|---|" + ("---|---|" if with_sfm else "")]
    for row, values in rows.items():
        line = f"| {row} | " + " | ".join(f"{values[k]:.1f}" for k in GAIN_KEYS) + " |"
        if with_sfm:
            line += f" {values['sfm']['registered']}/{values['sfm']['images']} | {values['sfm']['points']} |"
        lines.append(line)
    lines += ["", "| gain of adapted | AUC@5 | AUC@10 | AUC@20 | P (%) |", "|---|---|---|---|---|"]
    lines += [f"| over {reference} | " + " | ".join(f"{delta[k]:+.1f}" for k in GAIN_KEYS) + " |"
              for reference, delta in row_gains.items()]
    return "\n".join(lines)


def main(output=None, overrides=None):
    """Run the demo into ``output`` (default: a fresh temporary folder) with ``overrides`` of ``conf`` (e.g.
    {"seed": 12, "split": "val", "adapt": {"train": {"steps": 200}}}); returns {"conf", "rows", "gains",
    "selected", "minutes"}. An output folder keeps the settings it was made with: others are refused."""
    start = time.perf_counter()
    settings = config_io.merge(conf, overrides, "demo overrides", [f"adapt.{key}" for key in adapt.OPEN_KEYS])
    for key in ("images", "eval_images", "eval_pairs"):
        config_io.check_number(settings[key], key, "demo overrides", integer=True, minimum=8 if key == "images" else 2)
    if settings["split"] not in ("test", "val"):
        raise ValueError(f"demo split must be 'test' or 'val', got '{settings['split']}'")
    output = Path(output) if output is not None else Path(tempfile.mkdtemp(prefix="scenes-demo-"))
    output.mkdir(parents=True, exist_ok=True)
    logger.info("Demo output in %s", output)
    recorded = output / "demo-config.json"
    current = json.loads(json.dumps(settings))
    if recorded.exists():  # the split only chooses the scored pairs, and report only adds pictures and SfM; a key the
        # record lacks at today's default is an option added since (its folder ran without it)
        config_io.check_unchanged(json.loads(recorded.read_text()), current, str(recorded), ignore=("split", "report"),
                                  defaults=conf)
    with atomic_write(recorded) as tmp:
        tmp.write_text(json.dumps(current, indent=1))

    def lap(step):
        logger.info("Demo: %s (%.1f min)", step, (time.perf_counter() - start) / 60)

    collection, names = render_place(output, settings)
    photos = user_folder(collection, names["train"], output / "photos")
    lap("rendered the place")
    conf_name = settings["adapt"]["base"]["conf"]
    with run_size(conf_name, settings["match_long_side"]):
        adapted = adapt.main(settings["adapt"], photos, output / "adapt")
        lap("adapted")
        split = settings["split"]
        chosen = set(names[split])
        pairs = write_pairs(output / f"pairs-{split}.txt",
                            evenly_spaced([p for p in parse_pairs(collection / f"pairs-{split}.txt")
                                           if p[0] in chosen and p[1] in chosen], settings["eval_pairs"]))
        scored = sorted({name for pair in parse_pairs(pairs) for name in pair})
        weights = {"base": adapted["base_weights"], "bn_only": output / "adapt" / "runs" / "bn_only" / "model.pt",
                   "adapted": adapted["weights"]}
        rows = {}
        for row in ROWS:
            rows[row] = score_row(row, conf_name, weights[row], collection, pairs, scored, output / split,
                                  settings["report"])
            lap(f"{row} scored")
    if settings["report"]:
        pair = parse_pairs(pairs)[len(parse_pairs(pairs)) // 2]
        pictures(output, collection, pair, {row: output / split / "rows" / row for row in ROWS})
    row_gains = gains(rows)
    minutes = (time.perf_counter() - start) / 60
    summary = {"conf": settings, "rows": rows, "gains": row_gains, "selected": adapted["selected"],
               "best_step": adapted["best_step"], "minutes": minutes}
    with atomic_write(output / f"results-{split}.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=1))
    markdown = (f"# scenes-hloc demo: `{conf_name}` adapted to {len(names['train'])} unposed images of a new place "
                f"(seed {settings['seed']})\n\nThe guard kept **{adapted['selected']}** (step {adapted['best_step']}). "
                f"Relative pose on {len(parse_pairs(pairs))} posed pairs of another trajectory of the place "
                f"({split}), matched through match_dense at a long side of {settings['match_long_side']}"
                + (f"; SfM of their {len(scored)} images with pycolmap" if settings["report"] else "") + ":\n\n"
                + table(rows, row_gains) + "\n\n"
                + (f"Pictures: {', '.join(f'matches_{row}.png' for row in ROWS)} (green: squared symmetric epipolar "
                   f"distance below {EPI_THRESHOLD:g}); adapt's report: adapt/report.md.\n"
                   if settings["report"] else ""))
    with atomic_write(output / f"results-{split}.md") as tmp:
        tmp.write_text(markdown)
    print(markdown)
    print(f"Demo finished in {minutes:.1f} min; results in {output}. Adapt your own images: "
          f"scenes-hloc adapt --images DIR --output DIR")
    return summary
