"""Piecewise-planar rooms: walls, floor and ceiling, boxes and pillars, textured with photographs.

The photographs are the ones scikit-image ships inside its wheel (no download). Mostly flat ones
(clock, cell, microaneurysms, hubble_deep_field, retina, moon) are left out: they would give large
textureless regions. ``cat`` is the same picture as ``chelsea`` and is not offered, so two photo
sets can never share an image under different names.
"""
import functools

import cv2
import numpy as np
import skimage.data

from .render import Quad, mip_pyramid


def _stereo_left():
    return skimage.data.stereo_motorcycle()[0]


PHOTOS = {
    "astronaut": skimage.data.astronaut,
    "brick": skimage.data.brick,
    "camera": skimage.data.camera,
    "chelsea": skimage.data.chelsea,
    "coffee": skimage.data.coffee,
    "coins": skimage.data.coins,
    "grass": skimage.data.grass,
    "gravel": skimage.data.gravel,
    "immunohistochemistry": skimage.data.immunohistochemistry,
    "motorcycle": _stereo_left,
    "page": skimage.data.page,
    "rocket": skimage.data.rocket,
    "text": skimage.data.text,
}


@functools.lru_cache(maxsize=None)
def load_photo(name):
    """RGB uint8 photograph with locally equalised contrast, so flat areas still carry texture."""
    image = PHOTOS[name]()
    if image.ndim == 2:
        image = np.stack([image] * 3, axis=-1)
    lab = cv2.cvtColor(np.ascontiguousarray(image[..., :3]), cv2.COLOR_RGB2LAB)
    lab[..., 0] = cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8)).apply(lab[..., 0])
    return cv2.cvtColor(lab, cv2.COLOR_LAB2RGB)


# Matchers like LoFTR work on 1/8-resolution features: a patch must keep contrast there. Mean
# |Laplacian| (grey levels) of the crop shrunk 8x; flat sky or blank paper scores below 10.
_MIN_COARSE_DETAIL = 20.0
_CROP_ATTEMPTS = 20


def _coarse_detail(patch):
    side = max(patch.shape[0] // 8, 8)
    grey = cv2.cvtColor(cv2.resize(patch, (side, side), interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2GRAY)
    return float(np.abs(cv2.Laplacian(grey.astype(np.float32), cv2.CV_32F)).mean())


def _detailed_crop(rng, photos, side):
    """A random square crop, resized to ``side`` texels, with enough coarse-scale detail (best of a few tries)."""
    best, best_detail = None, -1.0
    for _ in range(_CROP_ATTEMPTS):
        photo = load_photo(photos[rng.integers(len(photos))])
        h, w = photo.shape[:2]
        crop = int(rng.uniform(0.3, 0.8) * min(h, w))
        y, x = rng.integers(h - crop + 1), rng.integers(w - crop + 1)
        interpolation = cv2.INTER_AREA if side < crop else cv2.INTER_CUBIC
        patch = cv2.resize(photo[y:y + crop, x:x + crop], (side, side), interpolation=interpolation)
        detail = _coarse_detail(patch)
        if detail > best_detail:
            best, best_detail = patch, detail
        if detail >= _MIN_COARSE_DETAIL:
            break
    return best


def _recoloured_patch(rng, photos, side, recolour):
    """A detailed photo crop of ``side`` texels, randomly mirrored and recoloured."""
    patch = _detailed_crop(rng, photos, side).astype(np.float32)
    if rng.random() < 0.5:
        patch = patch[:, ::-1]
    if rng.random() < 0.3:
        patch = patch[..., rng.permutation(3)]
    gains = rng.uniform(1 - recolour, 1 + recolour, size=3).astype(np.float32)
    return np.clip(patch * gains, 0, 255).astype(np.uint8)


def make_texture(rng, photos, width, height, patch_texels, recolour):
    """A width x height uint8 texture tiled from independent photo patches (no repeated pattern)."""
    texture = np.empty((height, width, 3), dtype=np.uint8)
    side = max(int(patch_texels * rng.uniform(0.7, 1.3)), 8)
    # A random phase, so patch seams don't line up with the rectangle's edges.
    y0, x0 = -int(rng.integers(side)), -int(rng.integers(side))
    for y in range(y0, height, side):
        for x in range(x0, width, side):
            patch = _recoloured_patch(rng, photos, side, recolour)
            ys, xs = slice(max(y, 0), min(y + side, height)), slice(max(x, 0), min(x + side, width))
            texture[ys, xs] = patch[ys.start - y:ys.stop - y, xs.start - x:xs.stop - x]
    return texture


def _vertical_face(centre_xy, normal_xy, width, z_bottom, z_top):
    """Rectangle standing on the floor plan, visible from the side ``normal_xy`` points to.

    axis_b points down, so texture rows run top to bottom like the photographs'.
    """
    normal = np.array([*normal_xy, 0.0])
    axis_a = np.cross(normal, [0.0, 0.0, 1.0])
    origin = np.array([*centre_xy, z_top]) - axis_a * width / 2
    return origin, axis_a, np.array([0.0, 0.0, -1.0]), (width, z_top - z_bottom)


def _cuboid_faces(centre_xy, yaw, half_x, half_y, height, with_top):
    """Outward faces of an upright cuboid standing on the floor (its bottom is never seen)."""
    u = np.array([np.cos(yaw), np.sin(yaw)])
    v = np.array([-np.sin(yaw), np.cos(yaw)])
    centre_xy = np.asarray(centre_xy)
    faces = [_vertical_face(centre_xy + sign * half * axis, sign * axis, 2 * other, 0.0, height)
             for axis, half, other in ((u, half_x, half_y), (v, half_y, half_x)) for sign in (1, -1)]
    if with_top:
        corner = centre_xy - u * half_x - v * half_y
        faces.append((np.array([*corner, height]), np.array([*u, 0.0]), np.array([*v, 0.0]), (2 * half_x, 2 * half_y)))
    return faces


def _room_faces(length, width, height):
    """Inward faces of the room [0, length] x [0, width] x [0, height]."""
    return [
        (np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), (length, width)),  # floor
        (np.array([0, 0, height]), np.array([0, 1.0, 0]), np.array([1.0, 0, 0]), (width, length)),  # ceiling
        _vertical_face((length / 2, 0), (0, 1), length, 0, height),
        _vertical_face((length / 2, width), (0, -1), length, 0, height),
        _vertical_face((0, width / 2), (1, 0), width, 0, height),
        _vertical_face((length, width / 2), (-1, 0), width, 0, height),
    ]


def _distance_to_footprint(points_xy, centre_xy, yaw, half_x, half_y):
    """Distance from 2-D points to a rotated rectangle (0 inside)."""
    rotation = np.array([[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]])
    local = np.abs((points_xy - centre_xy) @ rotation.T)
    outside = np.maximum(local - [half_x, half_y], 0)
    return np.hypot(outside[:, 0], outside[:, 1])


def place_obstacles(rng, conf, keep_clear_xy):
    """Boxes and pillars as (centre_xy, yaw, half_x, half_y, height, is_pillar), clear of the camera paths."""
    length, width, height = conf["room_size"]
    obstacles = []
    wanted = [False] * conf["num_boxes"] + [True] * conf["num_pillars"]
    for is_pillar in wanted:
        for _ in range(200):  # rejection sampling; a crowded room simply gets fewer obstacles
            if is_pillar:
                half_x = half_y = rng.uniform(*conf["pillar_width"]) / 2
                obstacle_height = height
            else:
                half_x, half_y = rng.uniform(*conf["box_size"], size=2) / 2
                obstacle_height = rng.uniform(*conf["box_height"])
            yaw = rng.uniform(0, np.pi / 2)
            reach = np.hypot(half_x, half_y)
            centre = rng.uniform([reach, reach], [length - reach, width - reach])
            if _distance_to_footprint(keep_clear_xy, centre, yaw, half_x, half_y).min() < conf["clearance"]:
                continue
            # Circumscribed-circle separation: obstacles never intersect, so every face stays a plain quad.
            if any(np.linalg.norm(centre - o[0]) < reach + np.hypot(o[2], o[3]) + 0.1 for o in obstacles):
                continue
            obstacles.append((centre, yaw, half_x, half_y, obstacle_height, is_pillar))
            break
    return obstacles


def build_scene(rng, conf, keep_clear_xy):
    """Quads, their texture mip pyramids and the texel density, for the room described by ``conf``."""
    faces = _room_faces(*conf["room_size"])
    for centre, yaw, half_x, half_y, obstacle_height, is_pillar in place_obstacles(rng, conf, keep_clear_xy):
        faces += _cuboid_faces(centre, yaw, half_x, half_y, obstacle_height, with_top=not is_pillar)
    light = np.array([*rng.uniform(-0.5, 0.5, size=2), 1.0])
    light /= np.linalg.norm(light)
    density = conf["texels_per_metre"]
    quads, pyramids = [], []
    for origin, axis_a, axis_b, size in faces:
        texture = make_texture(rng, conf["photos"], int(np.ceil(size[0] * density)) + 1,
                               int(np.ceil(size[1] * density)) + 1, int(conf["photo_span"] * density), conf["recolour"])
        normal = np.cross(axis_a, axis_b)
        # View-independent (Lambertian) shading keeps corresponding pixels photometrically equal.
        brightness = conf["ambient"] + (1 - conf["ambient"]) * max(float(normal @ light), 0.0)
        quads.append(Quad(origin, axis_a, axis_b, size, len(pyramids), brightness))
        pyramids.append(mip_pyramid(texture))
    return quads, pyramids, density
