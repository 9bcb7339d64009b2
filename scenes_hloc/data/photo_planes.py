"""Posed collections with exact depth from photographs: each photograph is a textured plane seen by random cameras.

A view of a plane is a homography of the photograph, so its pairs have exact correspondences, like the
homography pairs LightGlue and SuperPoint pre-train on, but written as a posed collection (images/, depth/,
sparse/, pairs-*.txt, the layout of the rendered rooms): the depth supervision (LoFTR's losses) and SCENES' pose
supervision train on it unchanged, and real photographs' textures join the rendered rooms' in pre-training.

Each photograph lies in the plane z = 0 of the world, one unit wide, centred at the origin. A view looks at a
random point of the photograph from a random direction within ``max_tilt_deg`` of the plane's normal, at a random
distance, with a random roll, and is kept only when the whole image sees the photograph (``margin`` inside its
border); then the sensor effects of the rendered rooms (exposure, blur, vignetting, noise, gamma) are applied.
Pairs are the views of one photograph two by two where at least ``min_overlap`` of the first view's pixels (on a
grid) lie in the second; the last ``val_photos`` photographs in name order are held out for ``pairs-val.txt``.

``SKIMAGE_PHOTOS``: the photographs scikit-image ships (its ``skimage.data``), each with the licence its
docstring states; ``scenes-hloc prepare-photo-planes --source skimage`` builds from them.
"""
import json
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from .. import config as config_io
from .. import logger
from ..io import atomic_write
from ..io.colmap import write_posed_model
from ..io.pairs import write_pairs
from .prepare import record_libraries, warn_if_other_libraries, write_image
from .sensor import apply_sensor

confs = {
    "default": {
        "image_size": [320, 240],
        "focal": 250.0,  # px: the rendered rooms' camera
        "views_per_photo": 6,
        "distance": [0.35, 0.7],  # camera to its look-at point, in photograph widths
        "max_tilt_deg": 45.0,  # viewing direction from the plane's normal
        "max_roll_deg": 30.0,
        "margin": 0.02,  # of the photograph's width: every pixel sees the photograph at least this far inside
        "val_photos": 2,
        "min_overlap": 0.3,
        "sensor": {"exposure": [0.7, 1.3], "shutter": 0.0, "vignetting": 0.2, "noise": 0.01, "shot_noise": 0.0,
                   "gamma": [0.8, 1.25]},
        "max_blur_px": 1.5,  # a random straight motion blur of up to this length per view
        "seed": 0,
    },
}
# scikit-image's photographs (name: licence, as its skimage.data docstrings state them)
SKIMAGE_PHOTOS = {
    "astronaut": "public domain (NASA)",
    "brick": "CC0 (CC0Textures)",
    "camera": "CC0 (Lav Varshney)",
    "chelsea": "CC0 (Stefan van der Walt)",
    "coffee": "CC0 (Rachel Michetti)",
    "coins": "no known copyright restrictions (Walters Art Museum)",
    "grass": "CC0 (CC0Textures)",
    "gravel": "CC0 (CC0Textures)",
    "hubble_deep_field": "public domain (NASA)",
    "immunohistochemistry": "no known copyright restrictions",
    "retina": "CC0 1.0 (Häggström)",
    "rocket": "public domain (SpaceX)",
}
MAX_TRIES = 200  # random poses tried per view before the photograph is declared too small for the camera


def export_skimage_photos(folder):
    """Write ``SKIMAGE_PHOTOS`` as PNGs into ``folder``; returns {file name: licence}."""
    from skimage import data

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    licences = {}
    for name, licence in SKIMAGE_PHOTOS.items():
        image = getattr(data, name)()
        image = image if image.ndim == 2 else cv2.cvtColor(image[..., :3], cv2.COLOR_RGB2BGR)
        write_image(folder / f"{name}.png", image)
        licences[f"{name}.png"] = licence
    return licences


def look_at(centre, target, roll):
    """World-to-camera (R, t) of a camera at ``centre`` looking at ``target``, image y towards world -y, rolled."""
    forward = (target - centre) / np.linalg.norm(target - centre)
    right = np.cross(forward, [0.0, -1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    cos, sin = np.cos(roll), np.sin(roll)
    R = np.array([[cos, -sin, 0], [sin, cos, 0], [0, 0, 1]]) @ R
    return R, -R @ centre


def plane_homography(K, R, t):
    """H [3, 3] from plane coordinates (X, Y) of z = 0 to pixels: K [r1 r2 t]."""
    return K @ np.column_stack([R[:, 0], R[:, 1], t])


def plane_depth(K, R, t, width, height):
    """float32 [H, W] camera z-depth of the plane z = 0 at each pixel (0 where a ray misses it)."""
    normal = R[:, 2]  # the plane's normal in camera coordinates; the plane is normal·x = normal·t
    xs, ys = np.meshgrid(np.arange(width), np.arange(height))
    rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K).T  # z = 1
    denominator = rays @ normal
    depth = np.where(np.abs(denominator) > 1e-12, (normal @ t) / np.where(denominator == 0, 1, denominator), 0)
    return np.where(depth > 0, depth, 0).astype(np.float32)


def sample_view(rng, conf, K, photo_size):
    """(R, t) of a random camera whose whole image sees the photograph (photo_size (w, h) in its pixels)."""
    width, height = conf["image_size"]
    half = np.array([0.5, 0.5 * photo_size[1] / photo_size[0]])  # the photograph's half extent, unit width
    corners = np.array([[0, 0, 1], [width - 1, 0, 1], [0, height - 1, 1], [width - 1, height - 1, 1]], float)
    for _ in range(MAX_TRIES):
        target = np.append(rng.uniform(-0.5, 0.5, 2) * half, 0.0)
        tilt, azimuth = np.radians(rng.uniform(0, conf["max_tilt_deg"])), rng.uniform(0, 2 * np.pi)
        direction = np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)])
        centre = target + rng.uniform(*conf["distance"]) * direction
        R, t = look_at(centre, target, np.radians(rng.uniform(-1, 1) * conf["max_roll_deg"]))
        seen = corners @ np.linalg.inv(plane_homography(K, R, t)).T
        if np.all(seen[:, 2] > 0):
            plane_points = seen[:, :2] / seen[:, 2:]
            if np.all(np.abs(plane_points) <= half - conf["margin"]):
                return R, t
    raise ValueError(f"No view of {conf['image_size']} px at focal {conf['focal']} sees only the photograph within "
                     f"{MAX_TRIES} tries: reduce 'distance' or 'max_tilt_deg'.")


def overlap(K, pose0, pose1, size, step=16):
    """Share of view0's grid pixels that the plane maps inside view1."""
    width, height = size
    ys, xs = np.mgrid[step // 2:height:step, step // 2:width:step]
    grid = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], 1)
    mapped = grid @ (plane_homography(K, *pose1) @ np.linalg.inv(plane_homography(K, *pose0))).T
    x, y = mapped[:, 0] / mapped[:, 2], mapped[:, 1] / mapped[:, 2]
    return float(np.mean((mapped[:, 2] > 0) & (x >= 0) & (x <= width - 1) & (y >= 0) & (y <= height - 1)))


def render_view(photo, K, R, t, size):
    """The view (uint8, the photograph's channels) of the photograph [h, w(, 3)] as the plane z = 0, unit width."""
    height_px, width_px = photo.shape[:2]
    scale = width_px  # photograph pixels per plane unit; pixel centres at integers
    to_photo = np.array([[scale, 0, (width_px - 1) / 2], [0, scale, (height_px - 1) / 2], [0, 0, 1]])
    image_from_photo = plane_homography(K, R, t) @ np.linalg.inv(to_photo)
    # pre-blur a photograph seen smaller than its pixels, so the bilinear lookup does not alias
    shrink = np.sqrt(abs(np.linalg.det(image_from_photo[:2, :2] / image_from_photo[2, 2])))
    if shrink < 0.7:
        photo = cv2.GaussianBlur(photo, (0, 0), sigmaX=0.5 / shrink)
    return cv2.warpPerspective(photo, image_from_photo, tuple(size), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REFLECT)


def main(conf, source, output, licences=None):
    """Render the photographs of ``source`` (a folder, or 'skimage') as posed plane collections into ``output``.

    ``licences``: {file name: licence} of the photographs, or one licence for all of them (a folder from one
    package), written to collection.json (written last: a folder with it is complete, and is returned as it is
    when asked for again with the same settings; other settings are refused, naming them). Returns ``output``.
    """
    conf = config_io.merge(confs["default"], conf or {}, "photo_planes conf")
    output = Path(output)
    record_path = output / "collection.json"
    if record_path.exists():
        previous = json.loads(record_path.read_text())
        config_io.check_unchanged({"conf": previous["conf"], "source": previous["source"]},
                                  {"conf": conf, "source": str(source)}, record_path)
        warn_if_other_libraries(output)
        return output
    source_name = str(source)
    if source_name == "skimage":
        source = output / "photos"
        licences = export_skimage_photos(source)
    source = Path(source)
    if not source.is_dir():
        raise FileNotFoundError(f"Photographs folder {source} does not exist.")
    photos = sorted(p for p in source.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".tif", ".tiff"))
    if len(photos) <= conf["val_photos"]:
        raise ValueError(f"{source} holds {len(photos)} photographs; the collection needs more than the "
                         f"{conf['val_photos']} held out for validation.")
    width, height = conf["image_size"]
    K = np.array([[conf["focal"], 0, (width - 1) / 2], [0, conf["focal"], (height - 1) / 2], [0, 0, 1]])
    rng = np.random.default_rng(conf["seed"])
    names, rotations, translations, groups = [], [], [], []
    for folder, suffix in (("images", ".png"), ("depth", ".npy")):
        (output / folder).mkdir(parents=True, exist_ok=True)
        # files of an interrupted run with other photographs or more views would look like part of this one
        current = {f"{p.stem}_{i:02d}{suffix}" for p in photos for i in range(conf["views_per_photo"])}
        for stale in (output / folder).glob("*" + suffix):
            if stale.name not in current:
                stale.unlink()
    for photo_path in tqdm(photos, desc="photo planes", unit="photo"):
        photo = cv2.imread(str(photo_path), cv2.IMREAD_COLOR)
        if photo is None:
            raise ValueError(f"{photo_path}: not an image OpenCV can read.")
        views = []
        for index in range(conf["views_per_photo"]):
            R, t = sample_view(rng, conf, K, photo.shape[1::-1])
            linear = cv2.cvtColor(render_view(photo, K, R, t, (width, height)), cv2.COLOR_BGR2RGB) / 255.0
            blur = rng.uniform(-1, 1, 2) * conf["max_blur_px"] / np.sqrt(2)
            image = apply_sensor(linear.astype(np.float32), rng, conf["sensor"], blur)
            name = f"{photo_path.stem}_{index:02d}.png"
            write_image(output / "images" / name, cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            with atomic_write(output / "depth" / f"{Path(name).stem}.npy") as tmp, open(tmp, "wb") as f:
                np.save(f, plane_depth(K, R, t, width, height))
            names.append(name)
            rotations.append(R)
            translations.append(t)
            views.append((name, (R, t)))
        groups.append([(a, b) for i, (a, pose0) in enumerate(views) for b, pose1 in views[i + 1:]
                       if overlap(K, pose0, pose1, (width, height)) >= conf["min_overlap"]])
    split = len(groups) - conf["val_photos"]
    for name, members in (("train", groups[:split]), ("val", groups[split:])):
        write_pairs(output / f"pairs-{name}.txt", [pair for pairs in members for pair in pairs])
    write_posed_model(output / "sparse", names, [K] * len(names), rotations, translations,
                      [(width, height)] * len(names))
    if isinstance(licences, str):
        licences = {p.name: licences for p in photos}
    record = {"conf": conf, "photographs": {p.name: (licences or {}).get(p.name, "unknown") for p in photos},
              "source": source_name, "val_photographs": [p.name for p in photos[split:]]}
    record_libraries(output)
    with atomic_write(output / "collection.json") as tmp:
        tmp.write_text(json.dumps(record, indent=1))
    logger.info("Photo planes: %d photographs, %d views, %d train / %d val pairs in %s", len(photos), len(names),
                sum(map(len, groups[:split])), sum(map(len, groups[split:])), output)
    return output
