"""Pseudo-overlap of posed images without depth, and pair selection by its value.

SCENES (supplement, "Heuristic for Creating Image Pairs") pairs images of EuRoC-MAV and San
Francisco from poses alone: the ray of every pixel stops on a crude surface assumed around its own
camera (a hemisphere, a street-aligned box), these points are projected into the other image, and
a pair is kept when the score lies in a range — enough overlap to match, not so much that the
task is trivial. The score follows the authors' released EuRoC script:

    score(i, j) = (#points of i seen by j + #points of j seen by i) / (#grid points of i + of j)

A point is seen when it lies in front of the camera and inside the image (hloc pixel convention:
the image spans [-0.5, w - 0.5] x [-0.5, h - 0.5]). Occlusion is not modelled. Points the surface
marks invalid (San Francisco's front/back planes) count in the denominator only.

Poses are world-to-camera (x_cam = R x_world + t); K in hloc's pixel convention.
"""
import numpy as np
from tqdm import tqdm


def pixel_grid(width, height, step):
    """Centres [P, 2] of the step x step cells tiling a width x height image (hloc convention)."""
    xs = np.arange(step, width + 1, step) - (step + 1) / 2
    ys = np.arange(step, height + 1, step) - (step + 1) / 2
    if len(xs) == 0 or len(ys) == 0:
        raise ValueError(f"Grid step {step} px is larger than the {width}x{height} image.")
    grid_x, grid_y = np.meshgrid(xs, ys)
    return np.stack([grid_x.ravel(), grid_y.ravel()], -1)


def world_rays(K, R, grid):
    """Unit world directions [B, P, 3] of the rays through ``grid`` [P, 2] for K, R [B, 3, 3]."""
    homogeneous = np.concatenate([grid, np.ones((len(grid), 1))], -1)
    rays = np.einsum("bij,pj->bpi", np.linalg.inv(K), homogeneous)
    rays = np.einsum("bji,bpj->bpi", R, rays)  # R^T: camera to world
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def camera_centres(R, t):
    """World positions [B, 3] of the cameras with world-to-camera R [B, 3, 3], t [B, 3]."""
    return -np.einsum("bji,bj->bi", R, t)


def seen_counts(points, valid, K, R, t, sizes):
    """Per pair, how many valid ``points`` [B, P, 3] (world) fall inside camera b's image [B]."""
    # One projection matrix K [R | t]; the inside test is multiplied through by the depth z > 0
    # instead of dividing by it.
    projection = (K @ R).astype(points.dtype)
    offset = np.einsum("bij,bj->bi", K, t).astype(points.dtype)
    uvz = points @ projection.transpose(0, 2, 1) + offset[:, None]
    u, v, z = uvz[..., 0], uvz[..., 1], uvz[..., 2]
    width, height = (sizes[:, 0, None] - 0.5) * z, (sizes[:, 1, None] - 0.5) * z
    inside = (z > 1e-9) & (u > -0.5 * z) & (u < width) & (v > -0.5 * z) & (v < height)
    return (valid & inside).sum(-1)


def overlap_scores(pairs, surface_points, K, R, t, sizes):
    """Pseudo-overlap [M] of index ``pairs`` [M, 2].

    surface_points(indices) -> (points [B, P, 3] world, valid [B, P], in_image [B, P]) for image
    indices [B]: where each grid ray meets the assumed surface, whether that point may count as
    overlapping, and whether the grid point lies in the image at all (grids shared by images of
    different sizes); K, R [N, 3, 3], t [N, 3], sizes [N, 2] (w, h) per image.
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if len(pairs) == 0:
        return np.zeros(0)
    # Surface points are computed once per distinct image of the chunk, not once per pair side.
    images, inverse = np.unique(pairs, return_inverse=True)
    points, valid, in_image = surface_points(images)
    valid = valid & in_image
    counts = in_image.sum(-1)
    first, second = inverse.reshape(-1, 2).T
    i, j = pairs.T
    seen = (seen_counts(points[first], valid[first], K[j], R[j], t[j], sizes[j])
            + seen_counts(points[second], valid[second], K[i], R[i], t[i], sizes[i]))
    return seen / np.maximum(counts[first] + counts[second], 1)


def select_pairs(candidate_chunks, score, overlap_range, max_pairs=None, total=None, desc="pairs"):
    """Candidates whose score lies in [low, high], in candidate order, stopping at ``max_pairs``.

    candidate_chunks: iterable of index arrays [m, 2] (the caller shuffles them when it wants a
    random subset); score(chunk) -> [m]; total: number of candidates, for the progress bar.
    Returns (pairs [K, 2] int64, scores [K]).
    """
    low, high = overlap_range
    if not 0 <= low <= high <= 1:
        raise ValueError(f"overlap_range must satisfy 0 <= low <= high <= 1, got {overlap_range}.")
    kept, kept_scores, num_kept = [], [], 0
    with tqdm(total=total, desc=desc, unit="pair") as progress:
        for chunk in candidate_chunks:
            values = score(chunk)
            keep = (values >= low) & (values <= high)
            kept.append(chunk[keep])
            kept_scores.append(values[keep])
            num_kept += int(keep.sum())
            progress.update(len(chunk))
            if max_pairs is not None and num_kept >= max_pairs:
                break
    if not kept:
        return np.zeros((0, 2), np.int64), np.zeros(0)
    pairs, scores = np.concatenate(kept).astype(np.int64), np.concatenate(kept_scores)
    return pairs[:max_pairs], scores[:max_pairs]
