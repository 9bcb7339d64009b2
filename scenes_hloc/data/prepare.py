"""Image steps shared by the dataset adapters: crop and resize with exact intrinsics, atomic writes.

Intrinsics follow hloc's pixel convention (centre of the top-left pixel at (0, 0)). OpenCV's
resize aligns pixel centres the same way (src = (dst + 0.5) / scale - 0.5), so a resize by s maps
a principal point c to (c + 0.5) s - 0.5 and a focal length f to f s.

Every collection records the versions of the libraries that made its pixels (``libraries.json``): OpenCV, which
the package does not pin, samples, blurs, warps and encodes them, and the same settings rendered by two installs
have given images on which the same weights score 1-2 AUC@10 apart.
"""
import json
from pathlib import Path

import cv2
import numpy as np
import yaml

from .. import logger
from ..io import atomic_write

LIBRARIES_FILE = "libraries.json"


def centre_crop_box(width, height, target_width, target_height):
    """(x0, y0, w, h): the largest centred crop with the target aspect ratio.

    Sizes are floored and offsets rounded down, as in the SCENES EuRoC script (752x480 -> 640x480
    at x0 = 56).
    """
    if width * target_height > height * target_width:
        crop_w, crop_h = int(height * target_width / target_height), height
    else:
        crop_w, crop_h = width, int(width * target_height / target_width)
    return (width - crop_w) // 2, (height - crop_h) // 2, crop_w, crop_h


def crop_and_resize(image, K, box, size):
    """Crop ``box`` (x0, y0, w, h) out of ``image``, resize to ``size`` (w, h); returns (image, K)."""
    x0, y0, crop_w, crop_h = box
    new_w, new_h = size
    cropped = image[y0:y0 + crop_h, x0:x0 + crop_w]
    scale = np.array([new_w / crop_w, new_h / crop_h])
    K = np.array(K, dtype=np.float64)
    K[:2, 2] -= (x0, y0)
    if (new_w, new_h) != (crop_w, crop_h):
        interpolation = cv2.INTER_AREA if new_w * new_h < crop_w * crop_h else cv2.INTER_LINEAR
        cropped = cv2.resize(cropped, (new_w, new_h), interpolation=interpolation)
        K[:2, :2] *= scale[:, None]
        K[:2, 2] = (K[:2, 2] + 0.5) * scale - 0.5
    return np.ascontiguousarray(cropped), K


def longest_side_size(width, height, longest_side):
    """(w, h) scaled so that max(w, h) == longest_side, each side rounded, at least 1."""
    factor = longest_side / max(width, height)
    return max(int(round(width * factor)), 1), max(int(round(height * factor)), 1)


def write_image(path, image):
    """Write ``image`` atomically, encoded by the extension of ``path``."""
    path = Path(path)
    ok, encoded = cv2.imencode(path.suffix, image)
    if not ok:
        raise ValueError(f"OpenCV cannot encode an image as {path.suffix!r} for {path}.")
    with atomic_write(path) as tmp:
        tmp.write_bytes(encoded.tobytes())


def write_config(output_dir, conf):
    """``<output_dir>/config.yaml``: the resolved preparation settings, for provenance and readers (and the
    libraries that made the images, ``record_libraries``)."""
    record_libraries(output_dir)
    path = Path(output_dir) / "config.yaml"
    with atomic_write(path) as tmp:
        tmp.write_text(yaml.safe_dump(conf, sort_keys=False))
    return path


def library_versions():
    """{library: version} of this install's libraries that shape a collection's pixels (numpy draws its noise)."""
    return {"opencv": cv2.__version__, "numpy": np.__version__}


def record_libraries(output_dir):
    """Write ``<output_dir>/libraries.json`` with ``library_versions()``; the writers call it before their
    completion record, so a complete collection always has it."""
    with atomic_write(Path(output_dir) / LIBRARIES_FILE) as tmp:
        tmp.write_text(json.dumps(library_versions(), indent=1))


def recorded_libraries(output_dir):
    """The library versions that made the collection in ``output_dir``, or None when it records none (made before
    collections recorded them)."""
    path = Path(output_dir) / LIBRARIES_FILE
    return json.loads(path.read_text()) if path.exists() else None


def warn_if_other_libraries(output_dir):
    """A reused collection is kept as it is (a resumed training must see the data it started with), but when other
    library versions made it, scores on it compare only with scores on collections made by those: say so."""
    recorded, current = recorded_libraries(output_dir), library_versions()
    if recorded is not None and recorded != current:
        changed = ", ".join(f"{name} {recorded.get(name)} (this install: {version})"
                            for name, version in current.items() if recorded.get(name) != version)
        logger.warning(f"{output_dir} was made with {changed}: its images may differ from what this install makes "
                       "with the same settings, so compare scores on it only with scores on collections made by "
                       "the same libraries.")
