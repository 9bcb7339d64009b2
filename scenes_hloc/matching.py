"""Run a matcher on image files: read, resize, match, map keypoints back to the originals.

``preprocessing`` keys (hloc's match_dense semantics): ``grayscale`` (True), ``resize_max``
(downscale so the long side is at most this, OpenCV INTER_AREA; falsy = no resize) and
``dfactor`` (then floor each side to a multiple of it; 1 = none).
"""
from pathlib import Path

import cv2
import numpy as np
import torch

default_preprocessing = {"grayscale": True, "resize_max": None, "dfactor": 1}


def read_image(path, grayscale=True):
    """uint8 image [H, W] (grayscale) or [H, W, 3] RGB of the stored pixels (EXIF orientation ignored); a missing
    or unreadable file names the path."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"Image {path} does not exist.")
    if is_truncated_jpeg(path):
        raise ValueError(f"Image {path} is a truncated JPEG (no end-of-image marker): its decoded bottom would be "
                         "grey filler. Re-copy or remove it.")
    # the stored pixels, as COLMAP and hloc read them: imread would turn an EXIF-rotated photograph (a phone's
    # portrait shot) upright, and its keypoints would then lie in another frame than the camera's width and height
    mode = cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_COLOR
    image = cv2.imread(str(path), mode | cv2.IMREAD_IGNORE_ORIENTATION)
    if image is None:
        raise ValueError(f"Could not decode image {path}.")
    return image if grayscale else image[..., ::-1].copy()


def is_truncated_jpeg(path, tail=1024):
    """A JPEG file (SOI marker first) without the end-of-image marker in its last ``tail`` bytes (cameras may
    pad after it); libjpeg decodes such a file with grey filler and only a warning on stderr."""
    with open(path, "rb") as handle:
        if handle.read(2) != b"\xff\xd8":
            return False
        handle.seek(0, 2)
        handle.seek(max(0, handle.tell() - tail))
        return b"\xff\xd9" not in handle.read()


def preprocess(image, conf):
    """Resize as ``conf`` asks; returns (float tensor [C, h, w] in [0, 1], scale (w, h) original / resized)."""
    conf = {**default_preprocessing, **conf}
    height, width = image.shape[:2]
    size = np.array([width, height], dtype=np.float64)
    if conf["resize_max"] and max(width, height) > conf["resize_max"]:
        size = size * conf["resize_max"] / max(width, height)
    new_size = np.maximum(np.round(size).astype(int) // conf["dfactor"] * conf["dfactor"], conf["dfactor"])
    if tuple(new_size) != (width, height):
        interpolation = cv2.INTER_AREA if new_size.max() < max(width, height) else cv2.INTER_LINEAR
        image = cv2.resize(image, tuple(int(s) for s in new_size), interpolation=interpolation)
    tensor = torch.from_numpy(image).float() / 255.0
    tensor = tensor[None] if tensor.ndim == 2 else tensor.permute(2, 0, 1)
    return tensor, np.array([width, height], dtype=np.float64) / new_size


def rescale_keypoints(kpts, scale):
    """Keypoints [N, 2] of a resized image to the original, with hloc's pixel-centre rule."""
    return (kpts + 0.5) * scale - 0.5


def match_image_pair(model, image0, image1, preprocessing):
    """Match two uint8 images; returns numpy (kpts0 [M, 2], kpts1 [M, 2], scores [M]) in original pixels."""
    device = next(iter(model.parameters()), torch.empty(0)).device
    tensor0, scale0 = preprocess(image0, preprocessing)
    tensor1, scale1 = preprocess(image1, preprocessing)
    with torch.inference_mode():
        prediction = model({"image0": tensor0[None].to(device), "image1": tensor1[None].to(device)})
    kpts0 = prediction["keypoints0"].float().cpu().numpy()
    kpts1 = prediction["keypoints1"].float().cpu().numpy()
    scores = prediction["scores"].float().cpu().numpy()
    return rescale_keypoints(kpts0, scale0), rescale_keypoints(kpts1, scale1), scores
