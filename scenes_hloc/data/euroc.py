"""EuRoC-MAV (ASL layout) -> a posed collection in the package's common layout.

Input, per sequence folder ``<root>/<sequence>/mav0/``:

- ``cam0/data.csv``: ``timestamp [ns], filename`` (header line starting with ``#``);
- ``cam0/data/<filename>``: 8-bit grayscale frames (752x480);
- ``cam0/sensor.yaml``: ``T_BS`` (4x4 row-major ``data``: the camera pose in the body frame,
  p_B = T_BS p_S), ``intrinsics`` [fu, fv, cu, cv], ``distortion_model: radial-tangential`` with
  ``distortion_coefficients`` [k1, k2, p1, p2], ``resolution`` [w, h]. The ``%YAML:1.0`` header
  of these files is not YAML that PyYAML accepts, so directive lines are dropped before parsing;
- ``state_groundtruth_estimate0/data.csv``: ``timestamp, p_RS_R xyz, q_RS_R wxyz, ...``: the body
  pose in the world frame R.

``main(root, output_dir)`` writes under ``output_dir``:

- ``images/<sequence>/<timestamp>.png``: undistorted with the calibrated pinhole K kept as the new
  camera matrix (as the SCENES preparation script does), then the largest centred crop of the
  target aspect ratio is scaled to ``image_size``. At the default 640x480 this drops 56 columns
  on each side of the 752x480 frames and scales nothing, as the authors' evaluation does;
- ``sparse/``: PINHOLE cameras with the exact intrinsics of the prepared images and the
  world-to-camera poses of cam0: T_WC = T_WB(t) T_BS, the body pose interpolated at the image
  timestamp (linear in position, slerp in rotation, between the two bracketing ground-truth
  samples). Frames outside the ground-truth time span, or inside a gap of it longer than
  ``max_gap_s``, have no pose: they are left out, with a warning;
- ``pairs-train.txt``, ``pairs-test.txt``: pairs within each sequence whose pseudo-overlap lies in
  ``overlap_range`` (see ``pseudo_overlap``), the surface being a hemisphere around each camera:
  a horizontal plane at ``z_plane`` below it and a dome of radius ``radius`` centred at
  (x_cam, y_cam, z_plane) — z = -2 m, 10 m in the machine hall (MH), z = 0 m, 3 m in the Vicon
  rooms (V1, V2). Every ray stops at whichever of the two it meets first;
- ``config.yaml``: the resolved settings.

Split by sequence: the paper evaluates on "two held-out sequences of the highest difficulty, one
from the machine room and one from the indoor room", which the authors' ``test_list.txt`` names as
MH_05_difficult and V1_03_difficult; every other sequence present is training data.
"""
import zlib
from pathlib import Path

import cv2
import numpy as np
import yaml
from tqdm import tqdm

from .. import logger
from ..io.colmap import write_posed_model
from ..io.pairs import write_pairs
from .prepare import centre_crop_box, crop_and_resize, write_config, write_image
from .pseudo_overlap import camera_centres, overlap_scores, pixel_grid, select_pairs, world_rays

TEST_SEQUENCES = ("MH_05_difficult", "V1_03_difficult")
# (z_plane [m], dome radius [m]) by sequence prefix: SCENES supplement, Sec. A.
HEMISPHERES = {"MH": (-2.0, 10.0), "V1": (0.0, 3.0), "V2": (0.0, 3.0)}
# Range and pair budget of the authors' EuRoC pair script (overlap_range default, n_pairs_per_scene).
OVERLAP_RANGE = (0.4, 0.8)
PAIRS_PER_SEQUENCE = 500_000


def read_sensor_yaml(path):
    """Camera calibration of an ASL ``sensor.yaml``: {"T_BS" [4, 4], "K" [3, 3], "distortion" [4], "size" (w, h)}."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"Camera calibration {path} does not exist.")
    text = "\n".join(line for line in path.read_text().splitlines() if not line.lstrip().startswith("%"))
    try:
        conf = yaml.safe_load(text)
        T_BS = np.asarray(conf["T_BS"]["data"], dtype=np.float64).reshape(4, 4)
        fu, fv, cu, cv = (float(v) for v in conf["intrinsics"])
        distortion = np.asarray(conf["distortion_coefficients"], dtype=np.float64)
        width, height = (int(v) for v in conf["resolution"])
        camera_model, distortion_model = conf.get("camera_model", "pinhole"), conf["distortion_model"]
    except (yaml.YAMLError, KeyError, TypeError, ValueError) as error:
        raise ValueError(f"{path}: expected T_BS.data (16 numbers), intrinsics [fu, fv, cu, cv], "
                         f"distortion_model, distortion_coefficients and resolution [w, h]: {error!r}") from error
    if camera_model != "pinhole" or distortion_model != "radial-tangential" or distortion.shape != (4,):
        raise ValueError(f"{path}: only the pinhole camera with radial-tangential distortion [k1, k2, p1, p2] "
                         f"is supported, got {camera_model} / {distortion_model} {distortion.tolist()}.")
    if not np.allclose(T_BS[3], [0, 0, 0, 1]) or not np.allclose(T_BS[:3, :3] @ T_BS[:3, :3].T, np.eye(3), atol=1e-6):
        raise ValueError(f"{path}: T_BS is not a rigid transform: {T_BS.tolist()}")
    K = np.array([[fu, 0, cu], [0, fv, cv], [0, 0, 1]])
    return {"T_BS": T_BS, "K": K, "distortion": distortion, "size": (width, height)}


def _csv_rows(path, what):
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{what} {path} does not exist.")
    rows = []
    for line_number, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip() and not line.lstrip().startswith("#"):
            rows.append((line_number, [field.strip() for field in line.split(",")]))
    if not rows:
        raise ValueError(f"{what} {path} has no data rows.")
    return rows


def read_image_list(path):
    """``cam0/data.csv`` -> (timestamps int64 [N] in ns, filenames [N])."""
    timestamps, filenames = [], []
    for line_number, fields in _csv_rows(path, "Image list"):
        try:
            timestamps.append(int(fields[0]))
            filenames.append(fields[1])
        except (ValueError, IndexError) as error:
            raise ValueError(f"{path}:{line_number}: expected 'timestamp_ns,filename', "
                             f"got {','.join(fields)!r}") from error
    return np.array(timestamps, dtype=np.int64), filenames


def read_ground_truth(path):
    """``state_groundtruth_estimate0/data.csv`` -> (timestamps int64 [M] ns, positions [M, 3],
    quaternions wxyz [M, 4])."""
    timestamps, values = [], []
    for line_number, fields in _csv_rows(path, "Ground truth"):
        try:
            timestamps.append(int(fields[0]))
            values.append([float(v) for v in fields[1:8]])
        except ValueError as error:
            raise ValueError(f"{path}:{line_number}: expected 'timestamp_ns, p_x, p_y, p_z, q_w, q_x, q_y, q_z, ...': "
                             f"{error}") from error
        if len(values[-1]) != 7:
            raise ValueError(f"{path}:{line_number}: expected at least 8 columns, got {len(fields)}.")
    timestamps, values = np.array(timestamps, dtype=np.int64), np.array(values)
    if np.any(np.diff(timestamps) <= 0):
        raise ValueError(f"{path}: timestamps are not strictly increasing.")
    quaternions = values[:, 3:]
    norms = np.linalg.norm(quaternions, axis=1)
    if not np.all(np.abs(norms - 1) < 1e-3):
        raise ValueError(f"{path}: quaternion at row {int(np.argmax(np.abs(norms - 1)))} is not unit length.")
    return timestamps, values[:, :3], quaternions / norms[:, None]


def quaternion_to_matrix(q):
    """Rotation matrices [*, 3, 3] of unit quaternions q [*, 4] in (w, x, y, z) order."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def slerp(q0, q1, alpha):
    """Spherical interpolation [*, 4] between unit quaternions q0, q1 [*, 4] at fractions alpha [*]."""
    dot = np.sum(q0 * q1, -1)
    q1 = np.where(dot[..., None] < 0, -q1, q1)  # the shorter of the two arcs
    dot = np.clip(np.abs(dot), -1.0, 1.0)
    angle = np.arccos(dot)
    sin = np.sin(angle)
    close = sin < 1e-9
    safe_sin = np.where(close, 1.0, sin)
    w0 = np.where(close, 1 - alpha, np.sin((1 - alpha) * angle) / safe_sin)
    w1 = np.where(close, alpha, np.sin(alpha * angle) / safe_sin)
    q = w0[..., None] * q0 + w1[..., None] * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def interpolate_poses(gt_timestamps, positions, quaternions, timestamps, max_gap_ns):
    """Body poses at ``timestamps`` [N]: (R_WB [N, 3, 3], p_WB [N, 3], has_pose [N] bool).

    Linear in position and slerp in rotation between the bracketing samples; a timestamp equal to a
    sample takes it exactly. No pose outside the sampled span or across a gap longer than max_gap_ns.
    """
    last = len(gt_timestamps) - 1
    after = np.searchsorted(gt_timestamps, timestamps)  # first sample >= timestamp
    exact = (after <= last) & (gt_timestamps[np.minimum(after, last)] == timestamps)
    i1 = np.minimum(after, last)
    i0 = np.where(exact, i1, np.maximum(after - 1, 0))
    gap = gt_timestamps[i1] - gt_timestamps[i0]
    has_pose = exact | ((after > 0) & (after <= last) & (gap <= max_gap_ns))
    alpha = np.where(gap > 0, (timestamps - gt_timestamps[i0]) / np.maximum(gap, 1), 0.0)
    p = positions[i0] + alpha[:, None] * (positions[i1] - positions[i0])
    R = quaternion_to_matrix(slerp(quaternions[i0], quaternions[i1], alpha))
    return R, p, has_pose


def camera_from_world(R_WB, p_WB, T_BS):
    """World-to-camera (R [N, 3, 3], t [N, 3]) of a sensor with extrinsics T_BS on bodies at (R_WB, p_WB)."""
    R_WC = R_WB @ T_BS[:3, :3]
    p_WC = np.einsum("nij,j->ni", R_WB, T_BS[:3, 3]) + p_WB
    R = np.transpose(R_WC, (0, 2, 1))
    return R, -np.einsum("nij,nj->ni", R, p_WC)


def hemisphere_points(K, R, t, grid, z_plane, radius):
    """Where the rays of ``grid`` [P, 2] leave each camera's hemisphere: (points [B, P, 3], valid [B, P])."""
    rays = world_rays(K, R, grid)
    centres = camera_centres(R, t)
    height = (centres[:, 2] - z_plane)[:, None]
    dz = rays[..., 2]
    # |height e_z + s d| = radius, the positive root; height < radius keeps the root real.
    to_dome = -height * dz + np.sqrt(radius ** 2 - height ** 2 * (1 - dz ** 2))
    to_plane = np.where(dz < 0, height / np.where(dz < 0, -dz, 1.0), np.inf)
    distance = np.minimum(to_dome, to_plane)
    return centres[:, None] + distance[..., None] * rays, np.ones(distance.shape, bool)


def sequence_pairs(K, R, t, sizes, z_plane, radius, overlap_range, max_pairs, max_candidates, grid_step, rng, name):
    """Index pairs (i < j) of one sequence whose hemisphere pseudo-overlap lies in ``overlap_range``."""
    candidates = np.stack(np.triu_indices(len(R), 1), -1)
    if max_candidates is not None and len(candidates) > max_candidates:
        candidates = candidates[np.sort(rng.choice(len(candidates), size=max_candidates, replace=False))]
    grid = pixel_grid(*sizes[0], grid_step)
    # Once per image, not per pair: a sequence's points fit in memory (float32, 3700 frames x
    # 1200 points = 53 MB at the default grid); computed in slices to bound the float64 temporaries.
    points = np.concatenate([hemisphere_points(K[s], R[s], t[s], grid, z_plane, radius)[0].astype(np.float32)
                             for s in np.array_split(np.arange(len(R)), max(1, len(R) // 256))])

    def surface(indices):
        in_image = np.ones(points.shape[:2], bool)[indices]
        return points[indices], in_image, in_image

    def score(chunk):
        return overlap_scores(chunk, surface, K, R, t, sizes)

    chunks = np.array_split(candidates, max(1, len(candidates) // 1024))
    pairs, _ = select_pairs(chunks, score, overlap_range, total=len(candidates), desc=f"pairs {name}")
    if max_pairs is not None and len(pairs) > max_pairs:
        pairs = pairs[np.sort(rng.choice(len(pairs), size=max_pairs, replace=False))]
    return pairs


def find_sequences(root):
    """Sorted names of the folders of ``root`` that hold a ``mav0`` folder."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"EuRoC-MAV root {root} does not exist.")
    return sorted(p.name for p in root.iterdir() if (p / "mav0").is_dir())


def hemisphere_of(sequence, hemispheres):
    for prefix, hemisphere in hemispheres.items():
        if sequence.startswith(prefix):
            return hemisphere
    raise ValueError(f"No hemisphere for sequence {sequence}: its name starts with none of {sorted(hemispheres)}.")


def sequence_poses(sequence_dir, frame_step, max_gap_s):
    """Frames of one sequence that have ground truth: (timestamps [N], filenames, calibration, R, t world-to-camera)."""
    sequence_dir = Path(sequence_dir)
    cam_dir = sequence_dir / "mav0" / "cam0"
    timestamps, filenames = read_image_list(cam_dir / "data.csv")
    calibration = read_sensor_yaml(cam_dir / "sensor.yaml")
    gt_path = sequence_dir / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    gt_timestamps, positions, quaternions = read_ground_truth(gt_path)
    timestamps, filenames = timestamps[::frame_step], filenames[::frame_step]

    R_WB, p_WB, has_pose = interpolate_poses(gt_timestamps, positions, quaternions, timestamps,
                                             int(round(max_gap_s * 1e9)))
    if not has_pose.any():
        raise ValueError(f"No frame of {cam_dir / 'data.csv'} ({timestamps[0]}..{timestamps[-1]} ns) falls within "
                         f"the ground truth of {gt_path} ({gt_timestamps[0]}..{gt_timestamps[-1]} ns, "
                         f"gaps <= {max_gap_s} s).")
    if not has_pose.all():
        logger.warning(f"{sequence_dir.name}: {int((~has_pose).sum())} of {len(has_pose)} frames lie outside the "
                       f"ground truth of {gt_path} (or in a gap > {max_gap_s} s); they are left out.")
    R, t = camera_from_world(R_WB[has_pose], p_WB[has_pose], calibration["T_BS"])
    return timestamps[has_pose], [f for f, keep in zip(filenames, has_pose) if keep], calibration, R, t


def write_sequence_images(sequence_dir, output_dir, timestamps, filenames, calibration, image_size):
    """Undistort, crop and scale the frames; returns (names, K of the prepared images [3, 3])."""
    sequence_dir = Path(sequence_dir)
    cam_dir = sequence_dir / "mav0" / "cam0"
    width, height = calibration["size"]
    K_calibrated = calibration["K"]
    # Keeping K as the new camera matrix is what the SCENES script does; for EuRoC's barrel
    # distortion it also leaves the centred 640-wide crop free of undefined (black) borders.
    map_x, map_y = cv2.initUndistortRectifyMap(K_calibrated, calibration["distortion"], None, K_calibrated,
                                               (width, height), cv2.CV_32FC1)
    box = centre_crop_box(width, height, *image_size)
    names, K = [], None
    for timestamp, filename in zip(tqdm(timestamps, desc=sequence_dir.name, unit="image"), filenames):
        path = cam_dir / "data" / filename
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise FileNotFoundError(f"Frame {path} (listed in {cam_dir / 'data.csv'}) is missing or unreadable.")
        if image.shape[:2] != (height, width):
            raise ValueError(f"Frame {path} is {image.shape[1]}x{image.shape[0]}, but {cam_dir / 'sensor.yaml'} "
                             f"calibrates {width}x{height}.")
        undistorted = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        prepared, K = crop_and_resize(undistorted, K_calibrated, box, image_size)
        name = f"{sequence_dir.name}/{timestamp}.png"
        write_image(Path(output_dir) / "images" / name, prepared)
        names.append(name)
    return names, K


def main(root, output_dir, test_sequences=TEST_SEQUENCES, train_sequences=None, image_size=(640, 480),
         overlap_range=OVERLAP_RANGE, pairs_per_sequence=PAIRS_PER_SEQUENCE, candidates_per_sequence=2_000_000,
         frame_step=1, grid_step=16, max_gap_s=0.05, hemispheres=None, seed=0):
    """Prepare the EuRoC-MAV sequences under ``root`` into ``output_dir``; returns output_dir as a Path.

    test_sequences / train_sequences: sequence folder names (train: every other sequence found,
    when None). pairs_per_sequence caps the pairs kept per sequence (a random subset);
    candidates_per_sequence caps the pairs scored per sequence (a random subset of all i < j);
    None disables a cap. frame_step keeps every k-th frame. grid_step: pixel step of the
    pseudo-overlap grid. hemispheres: {sequence-name prefix: (z_plane, radius)} (default HEMISPHERES).
    """
    root, output_dir = Path(root), Path(output_dir)
    hemispheres = dict(HEMISPHERES if hemispheres is None else hemispheres)
    found = find_sequences(root)
    test_sequences = list(test_sequences)
    if train_sequences is None:
        train_sequences = [s for s in found if s not in test_sequences]
    train_sequences = list(train_sequences)
    missing = sorted(set(test_sequences + train_sequences) - set(found))
    if missing:
        raise FileNotFoundError(f"EuRoC-MAV sequences {missing} are not under {root} (found {found}).")
    shared = sorted(set(test_sequences) & set(train_sequences))
    if shared:
        raise ValueError(f"Sequences {shared} are in both the train and the test split.")
    if not test_sequences + train_sequences:
        raise ValueError(f"No EuRoC-MAV sequence (a folder holding mav0/) under {root}.")
    image_size = tuple(int(v) for v in image_size)

    all_names, all_K, all_R, all_t, all_sizes = [], [], [], [], []
    split_pairs = {"train": [], "test": []}
    for split, sequences in (("train", train_sequences), ("test", test_sequences)):
        for sequence in sequences:
            z_plane, radius = hemisphere_of(sequence, hemispheres)
            timestamps, filenames, calibration, R, t = sequence_poses(root / sequence, frame_step, max_gap_s)
            heights = camera_centres(R, t)[:, 2] - z_plane
            bad = np.flatnonzero((heights <= 0) | (heights >= radius))
            if len(bad):
                raise ValueError(f"{sequence}: the camera at {timestamps[bad[0]]} ns is {heights[bad[0]]:.2f} m above "
                                 f"the plane z = {z_plane} m; the hemisphere heuristic needs 0 < height < radius = "
                                 f"{radius} m.")
            names, K_image = write_sequence_images(root / sequence, output_dir, timestamps, filenames, calibration,
                                                   image_size)
            K, sizes = np.repeat(K_image[None], len(names), 0), np.tile(image_size, (len(names), 1))
            # A stream per sequence name: a sequence's pairs do not depend on which others are prepared.
            rng = np.random.default_rng([seed, zlib.crc32(sequence.encode())])
            pairs = sequence_pairs(K, R, t, sizes, z_plane, radius, overlap_range, pairs_per_sequence,
                                   candidates_per_sequence, grid_step, rng, sequence)
            split_pairs[split] += [(names[i], names[j]) for i, j in pairs]
            logger.info(f"{sequence} ({split}): {len(names)} images, {len(pairs)} pairs.")
            for collected, values in zip((all_names, all_K, all_R, all_t, all_sizes), (names, K, R, t, sizes)):
                collected.extend(values)

    write_posed_model(output_dir / "sparse", all_names, all_K, all_R, all_t, all_sizes)
    for split, pairs in split_pairs.items():
        write_pairs(output_dir / f"pairs-{split}.txt", pairs)
    write_config(output_dir, {
        "dataset": "euroc-mav", "root": str(root), "pose_source": "ground_truth",
        "train_sequences": train_sequences, "test_sequences": test_sequences, "image_size": list(image_size),
        "overlap_range": list(overlap_range), "pairs_per_sequence": pairs_per_sequence,
        "candidates_per_sequence": candidates_per_sequence, "frame_step": frame_step, "grid_step": grid_step,
        "max_gap_s": max_gap_s, "hemispheres": {k: list(v) for k, v in hemispheres.items()}, "seed": seed})
    return output_dir
