"""Windows cut from a training batch: the pixel scale a matcher matches at, for the cost of a window.

A matcher that matches photographs at a long side of 1024 and trains on whole images at 320 learns at another
pixel scale than the one it meets (a coarse cell then covers three times as much of the scene). Training on
windows of images loaded at the matching scale keeps that scale for the cost of the window's pixels.

Each item's two windows show the same part of the scene where the item carries a teacher's matches (its RANSAC
inliers, bootstrap and distill supervision): both are centred on one match drawn at random, each shifted by up to
a quarter of the window on its own (so that the match does not sit at one place in both), then moved inside the
image's valid region. Items without matches (pose and depth supervision) get windows at one relative place of both
images. Every geometric key follows its window's offset o (x_image = x_window + o): F and its uncertainty
directions (T1ᵀ F T0, renormalised to a unit F), the intrinsics (T⁻¹ K), the depth maps, the masks and the
teacher's matches (those outside either window become invalid). The draws come from a CPU generator per
(seed, step, rank), as the photometric ones do, so a resumed run cuts the windows an uninterrupted one would have.
"""
import torch

CROP_STREAM = 2  # keeps these draws apart from the sampler's and the photometric ones (photometric.batch_generator)
JITTER = 0.25  # a window's shift off the drawn match, at most this share of its size per axis
IMAGE_KEYS = ("image0", "image1", "mask0", "mask1", "depth0", "depth1")  # [B, (C,) H, W], cut to the window


def valid_extent(mask):
    """(width, height) of the valid region of a mask [H, W] (bool, valid from the top-left corner: padding lies
    bottom and right)."""
    return int(mask.any(0).sum()), int(mask.any(1).sum())


def offset(centre, extent, window):
    """The top-left corner (integer) of a window of size ``window`` centred near ``centre`` inside ``extent``."""
    return int(min(max(round(centre - window / 2), 0), max(extent - window, 0)))


def translation(ox, oy, like):
    """T [3, 3]: window pixels to image pixels, x_image = x_window + (ox, oy)."""
    T = torch.eye(3, dtype=like.dtype, device=like.device)
    T[0, 2], T[1, 2] = ox, oy
    return T


def window_offsets(batch, size, generator):
    """[B] of ((ox0, oy0), (ox1, oy1)): each item's window corners in its two images (the module's rule)."""
    width, height = size
    count = batch["image0"].shape[0]
    draws = torch.rand(count, 5, generator=generator).tolist()
    valid = batch["matches_valid"].bool().cpu()
    corners = []
    for b, (pick, jx0, jy0, jx1, jy1) in enumerate(draws):
        extents = [valid_extent(batch[f"mask{side}"][b]) for side in (0, 1)]
        anchors = valid[b].nonzero()[:, 0]
        if len(anchors):
            k = int(anchors[min(int(pick * len(anchors)), len(anchors) - 1)])
            centres = [batch[f"matches{side}"][b, k].tolist() for side in (0, 1)]
            shifts = ((jx0, jy0), (jx1, jy1))
            corners.append(tuple(
                (offset(cx + (2 * sx - 1) * JITTER * width, extent[0], width),
                 offset(cy + (2 * sy - 1) * JITTER * height, extent[1], height))
                for (cx, cy), (sx, sy), extent in zip(centres, shifts, extents)))
        else:  # one relative place in both images
            corners.append(tuple((int(jx0 * max(extent[0] - width, 0)), int(jy0 * max(extent[1] - height, 0)))
                                 for extent in extents))
    return corners


def crop_batch(batch, size, generator):
    """The batch with every item cut to windows of ``size`` [W, H] (a new dict; the module's rule).

    batch: the trainer's batch (``PairDataset`` items collated: image0/1 [B, C, H, W], mask0/1 and depth0/1
    [B, H, W], F [B, 3, 3], F_directions [B, 7, 3, 3], K0/K1 [B, 3, 3], matches0/1 [B, M, 2] with matches_valid
    [B, M]); generator: a CPU torch.Generator. Images smaller than the window: a ValueError naming the sizes.
    """
    width, height = size
    image_height, image_width = batch["image0"].shape[-2:]
    if width > image_width or height > image_height:
        raise ValueError(f"Training windows of {width}x{height} do not fit inputs of {image_width}x{image_height}: "
                         "give a larger input size or a smaller window.")
    corners = window_offsets(batch, size, generator)
    out = dict(batch)
    for key in IMAGE_KEYS:
        side = int(key[-1])
        out[key] = torch.stack([batch[key][b, ..., oy:oy + height, ox:ox + width]
                                for b, (ox, oy) in enumerate(c[side] for c in corners)])
    transforms = [[translation(*c[side], batch["F"]) for c in corners] for side in (0, 1)]
    T0, T1 = (torch.stack(t) for t in transforms)
    F = T1.transpose(1, 2) @ batch["F"] @ T0
    norm = F.flatten(1).norm(dim=1)[:, None, None]
    out["F"] = F / norm
    out["F_directions"] = (T1.transpose(1, 2)[:, None] @ batch["F_directions"] @ T0[:, None]) / norm[:, None]
    valid = batch["matches_valid"].bool()
    for side, T in ((0, T0), (1, T1)):
        out[f"K{side}"] = torch.linalg.inv(T).to(batch[f"K{side}"].dtype) @ batch[f"K{side}"]
        points = batch[f"matches{side}"] - T[:, None, :2, 2].to(batch[f"matches{side}"].dtype)
        out[f"matches{side}"] = points
        valid = valid & (points[..., 0] > -0.5) & (points[..., 0] < width - 0.5) & \
            (points[..., 1] > -0.5) & (points[..., 1] < height - 0.5)
    out["matches_valid"] = valid
    return out
