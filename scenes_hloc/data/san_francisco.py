"""San Francisco Landmarks (training database) -> a collection in the common layout, GPS-box pairs.

The SCENES paper fine-tunes on the database images, whose GPS poses are "frequently inaccurate by
up to dozens of metres": too coarse for supervision (training bootstraps F instead), good enough
to pick pairs. It does not describe the dataset's files, so this adapter reads a minimal layout
defined here: an image folder and a CSV with one row per image and the header

    name,track,latitude,longitude,altitude,heading,pitch,fx,fy,cx,cy

- ``name``: image path relative to the image folder (no whitespace);
- ``track``: id of a capture drive; within a track, rows are in capture order (the driving
  direction comes from them); the perspective images of one panorama share one location;
- ``latitude``, ``longitude`` (degrees, WGS84), ``altitude`` (m): camera position;
- ``heading``: azimuth of the optical axis, degrees clockwise from north; ``pitch``: degrees
  above the horizon; no roll;
- ``fx, fy, cx, cy``: pinhole intrinsics in pixels of the image as stored, hloc's convention
  (centre of the top-left pixel at (0, 0)). The images must be undistorted.

``main(image_dir, poses_csv, output_dir)`` writes under ``output_dir``:

- ``images/<name>``: scaled so that the longest side is ``longest_side`` (640), in the original
  format (a copy when already that size). Not padded on disk: padding to 640x640 (paper:
  "pad them to size 640x640") is a network-input step, bottom/right with a valid-pixel mask, as
  ``data.pairs_dataset`` does with ``resize_max: 640`` — so the stored K is exact for every pixel
  and a padded border can never be mistaken for image content. ``config.yaml`` records
  ``pad_to: [640, 640]``;
- ``sparse/``: PINHOLE cameras of the stored images, world-to-camera poses from GPS in a local
  east-north-up frame (metres, origin at the mean position). Approximate: ``config.yaml`` says
  ``pose_source: gps``; use them to select pairs, not as pose supervision;
- ``pairs-train.txt``: pairs whose pseudo-overlap (see ``pseudo_overlap``) lies in
  ``overlap_range``, the surface being a box around each camera aligned with the driving
  direction (vector from the preceding to the succeeding location of its track): sides 10 m left
  and right, bottom 2 m below, front and back 25 m ahead and behind, open top. A pixel whose ray
  leaves through the front or back plane never counts as overlapping;
- ``config.yaml``: the resolved settings.

The test set (598 phone images with the reference poses of Torii et al., pairs chosen by hand) is
a posed collection of its own and is not produced here.
"""
import csv
import shutil
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from ..io import atomic_write
from ..io.colmap import write_posed_model
from ..io.pairs import unwritable_names, write_pairs
from .prepare import crop_and_resize, longest_side_size, write_config, write_image
from .pseudo_overlap import camera_centres, overlap_scores, pixel_grid, select_pairs, world_rays

COLUMNS = ("name", "track", "latitude", "longitude", "altitude", "heading", "pitch", "fx", "fy", "cx", "cy")
# Street box of the SCENES supplement, Sec. A: (half width, depth below camera, half length) in metres.
STREET_BOX = (10.0, 2.0, 25.0)
# The paper bootstraps F on one million random pairs; the range is that of the authors' EuRoC script.
MAX_PAIRS = 1_000_000
OVERLAP_RANGE = (0.4, 0.8)
_WGS84_A, _WGS84_E2 = 6378137.0, 6.69437999014e-3


def read_poses_csv(path):
    """Rows of the poses CSV: (names, tracks, numbers [N, 9] of the numeric columns in COLUMNS order)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"Poses CSV {path} does not exist.")
    names, tracks, numbers = [], [], []
    with open(path, newline="") as handle:
        reader = csv.DictReader(handle)
        missing = [c for c in COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: missing columns {missing}; expected the header {','.join(COLUMNS)}.")
        for line_number, row in enumerate(reader, 2):
            try:
                values = [float(row[c]) for c in COLUMNS[2:]]
            except (TypeError, ValueError) as error:
                raise ValueError(f"{path}:{line_number}: non-numeric pose or intrinsics: {error}") from error
            if not np.all(np.isfinite(values)) or abs(values[0]) > 90 or values[5] <= 0 or values[6] <= 0:
                raise ValueError(f"{path}:{line_number}: invalid values {values} (latitude within +-90, fx, fy > 0).")
            name = (row["name"] or "").strip()
            if unwritable_names([name]):
                raise ValueError(f"{path}:{line_number}: image name {name!r} is empty or has whitespace "
                                 f"(hloc pairs files cannot hold it).")
            names.append(name)
            tracks.append(row["track"].strip())
            numbers.append(values)
    if not names:
        raise ValueError(f"Poses CSV {path} has no rows.")
    duplicates = sorted(name for name, count in Counter(names).items() if count > 1)
    if duplicates:
        raise ValueError(f"{path}: images listed twice: {duplicates[:5]}")
    return names, tracks, np.array(numbers)


def local_enu(latitude, longitude, altitude):
    """East-north-up metres [N, 3] around the mean position (tangent plane; fine at city scale)."""
    lat0 = np.deg2rad(np.mean(latitude))
    denominator = 1 - _WGS84_E2 * np.sin(lat0) ** 2
    meridian = _WGS84_A * (1 - _WGS84_E2) / denominator ** 1.5
    prime_vertical = _WGS84_A / np.sqrt(denominator)
    east = np.deg2rad(longitude - np.mean(longitude)) * prime_vertical * np.cos(lat0)
    north = np.deg2rad(latitude - np.mean(latitude)) * meridian
    return np.stack([east, north, altitude - np.mean(altitude)], -1)


def camera_from_heading(heading, pitch, positions):
    """World-to-camera (R [N, 3, 3], t [N, 3]) in ENU of cameras with x right, y down, z forward."""
    h, p = np.deg2rad(heading), np.deg2rad(pitch)
    forward = np.stack([np.sin(h) * np.cos(p), np.cos(h) * np.cos(p), np.sin(p)], -1)
    right = np.stack([np.cos(h), -np.sin(h), np.zeros_like(h)], -1)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward], 1)  # rows: camera axes in world coordinates
    return R, -np.einsum("nij,nj->ni", R, positions)


def location_ids(positions):
    """Index [N] of each image's location: horizontal position rounded to 1 cm."""
    _, inverse = np.unique(np.round(positions[:, :2] * 100).astype(np.int64), axis=0, return_inverse=True)
    return inverse.ravel()


def driving_directions(positions, tracks, locations, path="poses CSV"):
    """Unit horizontal driving direction [N, 3] per image: from the preceding to the succeeding
    location of its track (one-sided at the ends of a track)."""
    directions = np.zeros((len(positions), 3))
    rows_of_track = {}
    for row, track in enumerate(tracks):
        rows_of_track.setdefault(track, []).append(row)
    for track, rows in rows_of_track.items():
        rows = np.array(rows)
        # One stop per run of consecutive rows at the same location (a panorama's images).
        starts = np.flatnonzero(np.r_[True, locations[rows[1:]] != locations[rows[:-1]]])
        if len(starts) < 2:
            raise ValueError(f"{path}: track {track!r} has a single location; its driving direction is undefined.")
        stops = positions[rows[starts], :2]
        ahead, behind = np.r_[stops[1:], stops[-1:]], np.r_[stops[:1], stops[:-1]]
        central = ahead - behind
        forward = np.r_[stops[1:] - stops[:-1], stops[-1:] - stops[-2:-1]]
        # A stop between two visits of one place (a U-turn) has no central difference.
        degenerate = np.linalg.norm(central, axis=1) < 1e-6
        central[degenerate] = forward[degenerate]
        stop_of_row = np.cumsum(np.r_[True, locations[rows[1:]] != locations[rows[:-1]]]) - 1
        directions[rows, :2] = central[stop_of_row] / np.linalg.norm(central[stop_of_row], axis=1, keepdims=True)
    return directions


def street_box_points(K, R, t, directions, grid, box=STREET_BOX):
    """Where the rays of ``grid`` [P, 2] leave each camera's street box: (points [B, P, 3], valid [B, P]).

    Invalid: rays that leave through the front/back planes, or never (straight up along the street).
    """
    half_width, below, half_length = box
    rays = world_rays(K, R, grid)
    centres = camera_centres(R, t)
    lateral = np.cross(np.array([0.0, 0.0, 1.0]), directions)
    along = np.abs(np.einsum("bpi,bi->bp", rays, directions))
    across = np.abs(np.einsum("bpi,bi->bp", rays, lateral))
    down = -rays[..., 2]
    with np.errstate(divide="ignore"):
        to_side = np.where(across > 0, half_width / across, np.inf)
        to_bottom = np.where(down > 0, below / down, np.inf)
        to_end = np.where(along > 0, half_length / along, np.inf)
    distance = np.minimum(to_side, to_bottom)
    valid = np.isfinite(distance) & (distance < to_end)
    distance = np.where(valid, distance, 0.0)
    return centres[:, None] + distance[..., None] * rays, valid


def candidate_chunks(location_pairs, members, chunk_size=1024):
    """Image pairs of consecutive location pairs, every image of one with every image of the other."""
    chunk, size = [], 0
    for a, b in location_pairs:
        chunk.append(np.stack(np.meshgrid(members[a], members[b], indexing="ij"), -1).reshape(-1, 2))
        size += len(chunk[-1])
        if size >= chunk_size:
            yield np.concatenate(chunk)
            chunk, size = [], 0
    if chunk:
        yield np.concatenate(chunk)


def gps_pairs(K, R, t, sizes, directions, locations, overlap_range, max_pairs, max_distance, min_distance,
              grid_step, pad_to, box, rng):
    """Index pairs of images at different locations, at most max_distance apart, whose street-box
    pseudo-overlap lies in overlap_range; location pairs are visited in random order."""
    centres = camera_centres(R, t)
    num_locations = locations.max() + 1
    location_xy = np.zeros((num_locations, 2))
    location_xy[locations] = centres[:, :2]
    location_pairs = cKDTree(location_xy).query_pairs(max_distance, output_type="ndarray").reshape(-1, 2)
    distance = np.linalg.norm(location_xy[location_pairs[:, 0]] - location_xy[location_pairs[:, 1]], axis=1)
    # Images of one place (or nearly) differ by a rotation only: no baseline, no epipolar geometry.
    location_pairs = location_pairs[distance >= min_distance]
    location_pairs = location_pairs[rng.permutation(len(location_pairs))]
    order = np.argsort(locations, kind="stable")
    members = np.split(order, np.cumsum(np.bincount(locations, minlength=num_locations))[:-1])
    counts = np.array([len(m) for m in members])
    total = int(np.sum(counts[location_pairs[:, 0]] * counts[location_pairs[:, 1]]))
    # One grid over the padded canvas for every image (images sit at its top-left, as the network
    # sees them), so that images of different sizes have the same number of grid points.
    grid = pixel_grid(pad_to, pad_to, grid_step)

    def surface(indices):
        points, valid = street_box_points(K[indices], R[indices], t[indices], directions[indices], grid, box)
        in_image = ((grid[None, :, 0] < sizes[indices, 0, None] - 0.5)
                    & (grid[None, :, 1] < sizes[indices, 1, None] - 0.5))
        return points.astype(np.float32), valid, in_image

    def score(chunk):
        return overlap_scores(chunk, surface, K, R, t, sizes)

    pairs, _ = select_pairs(candidate_chunks(location_pairs, members), score, overlap_range, max_pairs,
                            total=total, desc="pairs")
    return pairs


def write_resized(source, target, longest_side):
    """Store ``source`` at ``target`` with its longest side at ``longest_side``.

    Returns (w, h, to_stored): the stored size and the 3x3 affine map from original to stored pixels.
    """
    image = cv2.imread(str(source), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise FileNotFoundError(f"Image {source} is missing or unreadable.")
    height, width = image.shape[:2]
    size = longest_side_size(width, height, longest_side)
    if size == (width, height):
        with atomic_write(target) as tmp:
            shutil.copyfile(source, tmp)
        return width, height, np.eye(3)
    resized, to_stored = crop_and_resize(image, np.eye(3), (0, 0, width, height), size)
    write_image(target, resized)
    return size[0], size[1], to_stored


def main(image_dir, poses_csv, output_dir, longest_side=640, pad_to=640, overlap_range=OVERLAP_RANGE,
         max_pairs=MAX_PAIRS, max_distance=50.0, min_distance=1.0, grid_step=16, box=STREET_BOX, seed=0):
    """Prepare the San Francisco training images of ``poses_csv`` into ``output_dir``; returns it as a Path.

    max_distance / min_distance (m): horizontal camera distances of the candidate pairs (pairs
    farther apart are not scored; closer ones have no baseline). max_pairs: stop once this many
    pairs are kept (None: score every candidate). box: (half width, depth below, half length) in m.
    """
    image_dir, output_dir = Path(image_dir), Path(output_dir)
    if longest_side > pad_to:
        raise ValueError(f"longest_side {longest_side} does not fit the {pad_to}x{pad_to} padded input.")
    names, tracks, numbers = read_poses_csv(poses_csv)
    latitude, longitude, altitude, heading, pitch, fx, fy, cx, cy = numbers.T
    positions = local_enu(latitude, longitude, altitude)
    locations = location_ids(positions)
    directions = driving_directions(positions, tracks, locations, poses_csv)
    R, t = camera_from_heading(heading, pitch, positions)

    K, sizes = np.zeros((len(names), 3, 3)), np.zeros((len(names), 2), np.int64)
    for index, name in enumerate(tqdm(names, desc="san francisco", unit="image")):
        width, height, to_stored = write_resized(image_dir / name, output_dir / "images" / name, longest_side)
        K[index] = to_stored @ np.array([[fx[index], 0, cx[index]], [0, fy[index], cy[index]], [0, 0, 1]])
        sizes[index] = width, height
    write_posed_model(output_dir / "sparse", names, K, R, t, sizes)

    rng = np.random.default_rng(seed)
    pairs = gps_pairs(K, R, t, sizes, directions, locations, overlap_range, max_pairs, max_distance, min_distance,
                      grid_step, pad_to, box, rng)
    write_pairs(output_dir / "pairs-train.txt", [(names[i], names[j]) for i, j in pairs])
    write_config(output_dir, {
        "dataset": "san-francisco-landmarks", "image_dir": str(image_dir), "poses_csv": str(poses_csv),
        "pose_source": "gps", "longest_side": longest_side, "pad_to": [pad_to, pad_to],
        "overlap_range": list(overlap_range), "max_pairs": max_pairs, "max_distance": max_distance,
        "min_distance": min_distance, "grid_step": grid_step, "street_box": list(box), "seed": seed})
    return output_dir
