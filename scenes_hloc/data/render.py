"""CPU rasteriser for textured planar rectangles seen by a pinhole camera (no GL).

Every surface is a rectangle, so the map from a pixel to the point its centre ray hits is a
homography, and the third homogeneous coordinate of that map is exactly the inverse camera depth.
Visibility is therefore an inverse-depth buffer computed analytically per pixel (exact at pixel
centres, no rasterisation rule at edges), and texturing is a trilinear mip-map lookup whose level
comes from the homography's Jacobian, so minified textures are filtered rather than aliased.

Pixel convention (hloc): the centre of the top-left pixel is (0, 0); pixel (u, v) sees the ray
K^-1 [u, v, 1]. Poses are world-to-camera, x_cam = R x_world + t.
"""
from dataclasses import dataclass

import cv2
import numpy as np

# cv2.remap refuses maps with a side of 32767 or more; pixel lists are folded into rows of this.
_REMAP_ROW = 4096


@dataclass(frozen=True)
class Quad:
    """A rectangle origin + a·axis_a + b·axis_b, 0 <= a <= size[0], 0 <= b <= size[1] (metres).

    Only the side that axis_a x axis_b points to is visible. Texel (x, y) of texture level 0 sits at
    a = (x + 0.5) / texels_per_metre, b = (y + 0.5) / texels_per_metre.
    """
    origin: np.ndarray
    axis_a: np.ndarray
    axis_b: np.ndarray
    size: tuple
    texture: int
    shade: float

    @property
    def normal(self):
        return np.cross(self.axis_a, self.axis_b)


def mip_pyramid(texture, min_side=8):
    """Levels of a uint8 texture, each a Gaussian-filtered half of the previous one."""
    levels = [texture]
    while min(levels[-1].shape[:2]) >= 2 * min_side:
        levels.append(cv2.pyrDown(levels[-1]))
    return levels


def _pixel_to_plane(quad, K, R, t):
    """3x3 G with G [u, v, 1] = [a, b, 1] / z for the plane of ``quad`` (z: camera depth)."""
    plane_to_camera = np.stack([R @ quad.axis_a, R @ quad.axis_b, R @ quad.origin + t], axis=1)
    return np.linalg.inv(K @ plane_to_camera)


def _projected_bbox(quad, K, R, t, width, height, near=1e-3):
    """Integer pixel box (x0, x1, y0, y1), inclusive, holding the quad's projection; None if off-screen."""
    (A, B) = quad.size
    corners = np.array([quad.origin + a * quad.axis_a + b * quad.axis_b for a, b in ((0, 0), (A, 0), (A, B), (0, B))])
    camera = corners @ R.T + t
    # Sutherland-Hodgman against z = near, so corners behind the camera don't flip the box.
    clipped = []
    for i in range(4):
        p, q = camera[i], camera[(i + 1) % 4]
        if p[2] >= near:
            clipped.append(p)
        if (p[2] >= near) != (q[2] >= near):
            clipped.append(p + (q - p) * (near - p[2]) / (q[2] - p[2]))
    if not clipped:
        return None
    projected = np.array(clipped) @ K.T
    xy = projected[:, :2] / projected[:, 2:]
    x0, y0 = np.maximum(np.floor(xy.min(0)).astype(int), 0)
    x1 = min(int(np.ceil(xy[:, 0].max())), width - 1)
    y1 = min(int(np.ceil(xy[:, 1].max())), height - 1)
    if x0 > x1 or y0 > y1:
        return None
    return x0, x1, y0, y1


def rasterise(quads, K, R, t, width, height):
    """Nearest visible quad per pixel centre.

    Returns quad index [H, W] (int16, -1 = no surface), plane coordinates a, b [H, W] (metres)
    and inverse depth [H, W] (float64, 0 = no surface).
    """
    centre = -R.T @ t
    inverse_depth = np.zeros((height, width))
    quad_index = np.full((height, width), -1, dtype=np.int16)  # int16: argsort uses radix sort
    coord_a = np.zeros((height, width))
    coord_b = np.zeros((height, width))
    for index, quad in enumerate(quads):
        if quad.normal @ (centre - quad.origin) <= 0:
            continue
        box = _projected_bbox(quad, K, R, t, width, height)
        if box is None:
            continue
        x0, x1, y0, y1 = box
        G = _pixel_to_plane(quad, K, R, t)
        u = np.arange(x0, x1 + 1, dtype=np.float64)[None, :]
        v = np.arange(y0, y1 + 1, dtype=np.float64)[:, None]
        w = G[2, 0] * u + (G[2, 1] * v + G[2, 2])
        current = inverse_depth[y0:y1 + 1, x0:x1 + 1]
        # w > current >= 0 also rejects rays that meet the plane behind the camera.
        closer = w > current
        with np.errstate(divide="ignore", invalid="ignore"):
            a = (G[0, 0] * u + (G[0, 1] * v + G[0, 2])) / w
            b = (G[1, 0] * u + (G[1, 1] * v + G[1, 2])) / w
        hit = closer & (a >= 0) & (a <= quad.size[0]) & (b >= 0) & (b <= quad.size[1])
        current[hit] = w[hit]
        quad_index[y0:y1 + 1, x0:x1 + 1][hit] = index
        coord_a[y0:y1 + 1, x0:x1 + 1][hit] = a[hit]
        coord_b[y0:y1 + 1, x0:x1 + 1][hit] = b[hit]
    return quad_index, coord_a, coord_b, inverse_depth


def _sample(level, x, y):
    """Bilinear lookup of texture ``level`` at texel coordinates x, y (1-D arrays); float32 [N, C]."""
    n = len(x)
    rows = -(-n // _REMAP_ROW)
    maps = np.zeros((2, rows * _REMAP_ROW), dtype=np.float32)
    maps[0, :n], maps[1, :n] = x, y
    shape = (rows, _REMAP_ROW)
    sampled = cv2.remap(level, maps[0].reshape(shape), maps[1].reshape(shape), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REFLECT)
    return sampled.reshape(rows * _REMAP_ROW, -1)[:n].astype(np.float32)


def shade(quads, pyramids, texels_per_metre, K, R, t, quad_index, coord_a, coord_b, inverse_depth):
    """Colour image [H, W, 3] float32 in [0, 1] of the rasterised quads (black where no surface)."""
    height, width = quad_index.shape
    image = np.zeros((height * width, 3), dtype=np.float32)
    flat_index = quad_index.ravel()
    order = np.argsort(flat_index, kind="stable")
    bounds = np.searchsorted(flat_index[order], np.arange(len(quads) + 1))
    for index, quad in enumerate(quads):
        pixels = order[bounds[index]:bounds[index + 1]]
        if len(pixels) == 0:
            continue
        G = _pixel_to_plane(quad, K, R, t).astype(np.float32)
        # float32 is ample here: texture coordinates need ~1e-3 texel, the mip level far less.
        a = coord_a.ravel()[pixels].astype(np.float32)
        b = coord_b.ravel()[pixels].astype(np.float32)
        w = inverse_depth.ravel()[pixels].astype(np.float32)
        # Squared texels per pixel along each image axis, from the Jacobian of the pixel-to-plane homography.
        along_u = (G[0, 0] - a * G[2, 0]) ** 2 + (G[1, 0] - b * G[2, 0]) ** 2
        along_v = (G[0, 1] - a * G[2, 1]) ** 2 + (G[1, 1] - b * G[2, 1]) ** 2
        footprint2 = np.maximum(along_u, along_v) * (texels_per_metre ** 2) / (w * w)
        levels = pyramids[quad.texture]
        lod = np.clip(0.5 * np.log2(np.maximum(footprint2, 1e-24)), 0, len(levels) - 1)
        lower = np.minimum(lod.astype(np.int16), max(len(levels) - 2, 0))
        fraction = (lod - lower)[:, None]
        colour = np.zeros((len(pixels), 3), dtype=np.float32)
        for level in np.unique(lower):
            sel = lower == level
            for offset, weight in ((0, 1 - fraction), (1, fraction)):
                if level + offset >= len(levels):
                    continue
                scale = texels_per_metre / 2 ** (level + offset)
                colour[sel] += weight[sel] * _sample(levels[level + offset], a[sel] * scale - 0.5, b[sel] * scale - 0.5)
        image[pixels] = colour * (quad.shade / 255)
    return image.reshape(height, width, 3)


def supersampled_intrinsics(K, factor):
    """Intrinsics of the same camera on a grid ``factor`` times finer (pixel centres kept consistent)."""
    # Coarse pixel u spans fine pixels whose centres average to factor * u + (factor - 1) / 2.
    fine_from_coarse = np.array([[factor, 0, (factor - 1) / 2], [0, factor, (factor - 1) / 2], [0, 0, 1.0]])
    return fine_from_coarse @ K


def render(quads, pyramids, texels_per_metre, K, R, t, width, height, supersample=1):
    """Render one view: colour [H, W, 3] float32 in [0, 1] and z-depth [H, W] float32 (0 = no surface).

    With ``supersample`` > 1 the colour is rendered on a finer grid and area-averaged, which
    anti-aliases silhouettes; depth is always exact at the output pixel centres.
    """
    visibility = rasterise(quads, K, R, t, width, height)
    inverse_depth = visibility[3]
    with np.errstate(divide="ignore"):
        depth = np.where(inverse_depth > 0, 1 / inverse_depth, 0).astype(np.float32)
    if supersample == 1:
        return shade(quads, pyramids, texels_per_metre, K, R, t, *visibility), depth
    K_fine = supersampled_intrinsics(K, supersample)
    fine = rasterise(quads, K_fine, R, t, width * supersample, height * supersample)
    image = shade(quads, pyramids, texels_per_metre, K_fine, R, t, *fine)
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA), depth
