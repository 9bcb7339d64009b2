"""Synthetic posed scenes: photo-textured rooms rendered along camera trajectories.

``main(config, output_dir)`` writes under ``output_dir``:

- ``images/000000.png`` ... RGB PNGs;
- ``depth/000000.npy`` ... float32 camera z-depth per pixel centre, same stem as the image;
  0 means no surface (never the case inside a closed room, but readers must treat it as unknown);
- ``sparse/`` a binary COLMAP model: PINHOLE cameras with the exact intrinsics and the
  world-to-camera poses used for rendering (no 3D points);
- ``pairs-train.txt`` / ``pairs-test.txt`` (and ``pairs-val.txt`` with ``val_fraction``) hloc pairs whose
  true overlap lies in ``overlap_range``;
- ``libraries.json`` the versions of OpenCV and numpy that rendered it (``prepare.record_libraries``: a reused
  collection made by other versions is kept, with a warning);
- ``config.yaml`` the resolved configuration, for provenance. It is written last: a folder with it is complete,
  and is returned as it is when asked for again with the same configuration; another one is refused, naming
  the changed keys.

Overlap of a pair = min over both directions of the share of pixels (on a grid every
``overlap_grid_step`` px) that are visible, unoccluded, in the other image, from depth and poses.

Train and test images come from two independent trajectories through the same room, like the
held-out sequences of the SCENES evaluation: no image, and no near-duplicate view from the same
stretch of trajectory, is in both splits, while the surfaces are shared, as in fine-tuning on a
target environment. The first images are the train sequence, then the test sequence, then (with
``val_fraction`` > 0) a validation sequence along a third trajectory of the same room, on which settings
are chosen so that the test pairs stay unseen. For a test on an unseen room, render another seed.

Everything is deterministic for a seed; each image draws its sensor noise from its own stream.
"""
import contextlib
from pathlib import Path

import cv2
import numpy as np
import torch
import yaml
from tqdm import tqdm

from .. import logger
from ..config import ConfigError, check_unchanged
from ..config import load as load_merged
from ..geometry import warp_points_with_depth
from ..io import atomic_write
from ..io.colmap import write_posed_model
from ..io.pairs import write_pairs
from .prepare import record_libraries, warn_if_other_libraries
from .render import render
from .scene import PHOTOS, build_scene
from .sensor import apply_sensor
from .trajectory import LoopTrajectory

DEFAULTS = {
    "seed": 0,
    "num_images": 200,
    "image_size": [640, 480],  # width, height
    "focal": 500.0,  # pixels, fx = fy; the principal point is the image centre
    "supersample": 1,  # >1 renders colour on a finer grid to anti-alias silhouettes (costs its square)
    "test_fraction": 0.25,
    "val_fraction": 0.0,  # > 0: a third trajectory for validation (it shapes the room, so 0 keeps old renders)
    "overlap_range": [0.1, 0.7],
    "pairs_per_image": 5,
    "overlap_grid_step": 8,
    "scene": {
        "room_size": [8.0, 6.0, 3.0],  # metres along x, y, z (z up)
        "num_boxes": 6,
        "box_size": [0.4, 1.4],
        "box_height": [0.3, 1.2],
        "num_pillars": 2,
        "pillar_width": [0.3, 0.6],
        "clearance": 0.6,  # minimum distance from any camera path to an obstacle
        "photos": ["astronaut", "brick", "camera", "chelsea", "coffee", "coins", "page", "text"],
        "texels_per_metre": 256.0,
        "photo_span": 1.0,  # metres covered by one photo patch
        "recolour": 0.25,  # per-channel gain jitter of each patch
        "ambient": 0.5,
    },
    "motion": {
        "step": 0.06,  # metres per frame along the loop
        "wall_margin": 1.0,
        "loop_radius": [0.5, 0.9],  # share of the room half-size (minus margin)
        "height": [1.3, 1.7],
        "height_period": 150.0,  # frames
        "inward_deg": 45.0,  # mean gaze offset from the heading towards the room centre
        "yaw_sway_deg": 35.0,
        "pitch_deg": -12.0,
        "pitch_sway_deg": 10.0,
        "roll_deg": 3.0,
        "sway_period": 90.0,
        "shake_m": 0.01,  # hand tremor
        "shake_deg": 0.4,
        "shake_period": 6.0,
    },
    "sensor": {
        "exposure": [0.9, 1.1],  # gain range, drawn per image
        "gamma": [1.0, 1.0],  # output = input ** gamma, drawn per image
        "noise": 0.003,  # read noise std (intensity in [0, 1])
        "shot_noise": 0.0,  # signal-dependent variance per unit intensity
        "vignetting": 0.0,  # intensity loss in the corners
        "shutter": 0.0,  # exposure time in frame intervals; > 0 gives motion blur
    },
}


def _check_types(conf, defaults, source, prefix=""):
    """Every value has its default's kind (numbers, lists of fixed length, names), so mistakes fail here."""
    for key, default in defaults.items():
        value, name = conf[key], prefix + key
        if isinstance(default, dict) and isinstance(value, dict):
            _check_types(value, default, source, name + ".")
            continue
        fixed_length = isinstance(default, list) and key != "photos"
        if not _same_kind(value, default) or (fixed_length and len(value) != len(default)):
            expected = "a mapping" if isinstance(default, dict) else f"like the default {default!r}"
            raise ConfigError(f"{source}: '{name}' must be {expected}, got {value!r}")


def _same_kind(value, default):
    if isinstance(default, dict):
        return isinstance(value, dict)
    if isinstance(default, list):
        return isinstance(value, list) and all(_same_kind(item, default[0]) for item in value)
    if isinstance(default, str):
        return isinstance(value, str)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    return isinstance(value, int) or isinstance(default, float)


def _check(conf, source):
    low, high = conf["overlap_range"]
    problems = []
    if not 0 <= low < high <= 1:
        problems.append(f"overlap_range {conf['overlap_range']} must satisfy 0 <= low < high <= 1")
    if not 0 < conf["test_fraction"] < 1 or not 0 <= conf["val_fraction"] < 1 - conf["test_fraction"]:
        problems.append(f"test_fraction {conf['test_fraction']} must be in (0, 1) and val_fraction "
                        f"{conf['val_fraction']} in [0, 1 - test_fraction)")
    if conf["num_images"] < 4:
        problems.append(f"num_images {conf['num_images']} must be at least 4")
    if min(conf["image_size"]) < 16 or conf["focal"] <= 0 or conf["supersample"] < 1 or conf["overlap_grid_step"] < 1:
        problems.append("image_size must be >= 16 px, focal > 0, supersample >= 1, overlap_grid_step >= 1")
    unknown = [name for name in conf["scene"]["photos"] if name not in PHOTOS]
    if unknown or not conf["scene"]["photos"]:
        problems.append(f"scene.photos {conf['scene']['photos']} must be a non-empty subset of {sorted(PHOTOS)}")
    if problems:
        raise ConfigError(f"{source}: " + "; ".join(problems))


def load_config(config):
    """The configuration from a YAML path or a dict, merged over DEFAULTS and validated."""
    conf = load_merged(config, DEFAULTS)
    source = "config dict" if isinstance(config, dict) else str(config)
    _check_types(conf, DEFAULTS, source)
    _check(conf, source)
    return conf


def intrinsics(conf):
    width, height = conf["image_size"]
    f = conf["focal"]
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])


def _relative(R0, t0, R1, t1):
    """4x4 transforms x1 = T x0 from world-to-camera poses (broadcast over leading dims)."""
    R = R1 @ np.swapaxes(R0, -1, -2)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t1 - np.einsum("...ij,...j->...i", R, t0)
    T[..., 3, 3] = 1
    return T


def motion_blur_vector(depth, K, trajectory, time, shutter):
    """Mean image motion (px) of the visible scene over the exposure [time - shutter/2, time + shutter/2]."""
    height, width = depth.shape
    v, u = np.mgrid[height // 10:height:height // 5, width // 10:width:width // 5].reshape(2, -1)
    z = depth[v, u].astype(np.float64)
    keep = z > 0
    rays = np.stack([u, v, np.ones_like(u)], -1)[keep] @ np.linalg.inv(K).T
    R, t = trajectory.poses([time - shutter / 2, time, time + shutter / 2])
    world = (rays * z[keep, None] - t[1]) @ R[1]
    ends = []
    for i in (0, 2):
        camera = world @ R[i].T + t[i]
        ends.append(camera[:, :2] / camera[:, 2:] * [K[0, 0], K[1, 1]])
    return (ends[1] - ends[0]).mean(0)


def grid_depth(depth, step):
    """Depth at pixel centres step//2 + k*step, the sampling grid of the overlap."""
    return depth[step // 2::step, step // 2::step]


@contextlib.contextmanager
def _single_torch_thread():
    # The overlap is hundreds of small tensor ops; on a loaded 2-core machine each parallel region
    # waits for a descheduled worker thread, which made them 10-30x slower than one thread (measured).
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def overlap_matrix(depths, K, R, t, step):
    """Symmetric [N, N] overlap of all views from grid depths [N, h, w] (see module docstring)."""
    count = len(depths)
    # Intrinsics of the subsampled grid: grid pixel j sits at full-resolution pixel step//2 + j*step.
    to_grid = np.array([[1 / step, 0, -(step // 2) / step], [0, 1 / step, -(step // 2) / step], [0, 0, 1]])
    K_grid = to_grid @ K
    h, w = depths.shape[1:]
    v, u = np.mgrid[:h, :w]
    points = np.stack([u.ravel(), v.ravel()], -1).astype(np.float64)
    depths = torch.as_tensor(depths, dtype=torch.float64)
    seen = np.zeros((count, count))
    with _single_torch_thread():
        for i in range(count):
            T = _relative(R[i], t[i], R, t)
            _, valid = warp_points_with_depth(points, depths[i], K_grid, K_grid, T, depth1=depths)
            seen[i] = valid.sum(-1).numpy() / max((depths[i] > 0).sum().item(), 1)
    overlap = np.minimum(seen, seen.T)
    np.fill_diagonal(overlap, 1.0)
    return overlap


def select_pairs(overlap, rng, overlap_range, pairs_per_image):
    """Index pairs (i < j): for each image, up to ``pairs_per_image`` random partners in range."""
    low, high = overlap_range
    chosen = set()
    for i in range(len(overlap)):
        partners = np.flatnonzero((overlap[i] >= low) & (overlap[i] <= high) & (np.arange(len(overlap)) != i))
        for j in rng.permutation(partners)[:pairs_per_image]:
            chosen.add((min(i, int(j)), max(i, int(j))))
    return sorted(chosen)


def _write_png(path, image):
    ok, encoded = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"Could not encode {path}")
    with atomic_write(path) as tmp:
        tmp.write_bytes(encoded.tobytes())


def _write_depth(path, depth):
    with atomic_write(path) as tmp, open(tmp, "wb") as f:
        np.save(f, depth)


def main(config, output_dir, num_images=None, seed=None):
    """Render the scene of ``config`` (YAML path or dict) into ``output_dir``; returns output_dir as a Path.

    ``num_images`` and ``seed``, when given, override the config's values.
    """
    conf = load_config(config)
    if num_images is not None:
        conf["num_images"] = int(num_images)
    if seed is not None:
        conf["seed"] = int(seed)
    _check(conf, "command line")
    output_dir = Path(output_dir)
    record = output_dir / "config.yaml"
    if record.exists():
        check_unchanged(yaml.safe_load(record.read_text()), conf, record, defaults=DEFAULTS)
        warn_if_other_libraries(output_dir)
        return output_dir
    width, height = conf["image_size"]
    K = intrinsics(conf)

    # Independent streams, so e.g. the number of images never changes the room or the noise of image 0
    # (a SeedSequence's k-th child is the same however many are spawned: the validation stream is new).
    scene_seq, train_seq, test_seq, pairs_seq, sensor_seq, val_seq = np.random.SeedSequence(conf["seed"]).spawn(6)
    splits = ("train", "test", "val") if conf["val_fraction"] > 0 else ("train", "test")
    trajectories = [LoopTrajectory(np.random.default_rng(s), conf["scene"]["room_size"], conf["motion"])
                    for s in (train_seq, test_seq, val_seq)[:len(splits)]]
    quads, pyramids, density = build_scene(np.random.default_rng(scene_seq), conf["scene"],
                                           np.vstack([trajectory.loop_xy for trajectory in trajectories]))
    num_test = min(max(2, int(round(conf["num_images"] * conf["test_fraction"]))), conf["num_images"] - 2)
    num_val = int(round(conf["num_images"] * conf["val_fraction"]))
    if conf["val_fraction"] > 0 and not 2 <= num_val <= conf["num_images"] - num_test - 2:
        raise ConfigError(f"val_fraction {conf['val_fraction']} of {conf['num_images']} images leaves fewer than "
                          "2 images in a split")
    split_sizes = [conf["num_images"] - num_test - num_val, num_test, num_val][:len(splits)]
    frames = [(trajectory, time) for trajectory, size in zip(trajectories, split_sizes) for time in range(size)]
    names = [f"{i:06d}.png" for i in range(len(frames))]
    sensor_streams = sensor_seq.spawn(len(frames))

    for folder, suffix in (("images", ".png"), ("depth", ".npy")):
        (output_dir / folder).mkdir(parents=True, exist_ok=True)
        # Files of an earlier, larger run would otherwise look like part of this one.
        current = {Path(name).stem + suffix for name in names}
        for stale in (output_dir / folder).glob("*" + suffix):
            if stale.name not in current:
                stale.unlink()

    step = conf["overlap_grid_step"]
    rotations, translations, grid_depths = [], [], []
    for name, (trajectory, time), stream in zip(tqdm(names, desc="synth", unit="image"), frames, sensor_streams):
        R, t = (x[0] for x in trajectory.poses([time]))
        linear, depth = render(quads, pyramids, density, K, R, t, width, height, conf["supersample"])
        shutter = conf["sensor"]["shutter"]
        blur = motion_blur_vector(depth, K, trajectory, time, shutter) if shutter > 0 else np.zeros(2)
        image = apply_sensor(linear, np.random.default_rng(stream), conf["sensor"], blur)
        _write_png(output_dir / "images" / name, image)
        _write_depth(output_dir / "depth" / (Path(name).stem + ".npy"), depth)
        rotations.append(R)
        translations.append(t)
        grid_depths.append(grid_depth(depth, step))
    R_all, t_all, grid_depths = np.array(rotations), np.array(translations), np.array(grid_depths)

    pairs_rng = np.random.default_rng(pairs_seq)
    offset = 0
    for split, size in zip(splits, split_sizes):
        members = slice(offset, offset + size)
        overlap = overlap_matrix(grid_depths[members], K, R_all[members], t_all[members], step)
        pairs = select_pairs(overlap, pairs_rng, conf["overlap_range"], conf["pairs_per_image"])
        write_pairs(output_dir / f"pairs-{split}.txt", [(names[offset + i], names[offset + j]) for i, j in pairs])
        if pairs:
            values = np.array([overlap[i, j] for i, j in pairs])
            logger.info(f"{split}: {size} images, {len(pairs)} pairs, overlap min/median/max "
                        f"{values.min():.2f}/{np.median(values):.2f}/{values.max():.2f}")
        else:
            logger.warning(f"{split}: no pair of its {size} images has an overlap in {conf['overlap_range']}")
        offset += size

    write_posed_model(output_dir / "sparse", names, np.repeat(K[None], len(names), 0), R_all, t_all,
                      np.repeat([[width, height]], len(names), 0))
    record_libraries(output_dir)
    with atomic_write(output_dir / "config.yaml") as tmp:
        tmp.write_text(yaml.safe_dump(conf, sort_keys=False))
    return output_dir
