"""Camera effects applied to a rendered view: exposure, motion blur, vignetting, noise, gamma."""
import cv2
import numpy as np


def line_kernel(vector):
    """Normalised blur kernel of a straight motion ``vector`` (pixels) centred on the pixel.

    Centred, so the blurred image stays registered to the pose at mid-exposure.
    """
    length = float(np.hypot(*vector))
    half = int(np.ceil(length / 2)) + 1
    kernel = np.zeros((2 * half + 1, 2 * half + 1), dtype=np.float32)
    steps = np.linspace(-0.5, 0.5, max(int(np.ceil(length * 4)), 2))
    x, y = half + steps * vector[0], half + steps * vector[1]
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    # Bilinear splatting keeps sub-pixel lengths and directions.
    for dx, dy, weight in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        np.add.at(kernel, (y0 + dy, x0 + dx), weight)
    return kernel / kernel.sum()


def apply_sensor(image, rng, conf, blur_vector):
    """uint8 image from a linear float [H, W, 3] render; ``blur_vector`` is the image motion (px) during exposure."""
    height, width = image.shape[:2]
    image = image * rng.uniform(*conf["exposure"])
    if np.hypot(*blur_vector) > 0.1:
        image = cv2.filter2D(image, -1, line_kernel(blur_vector), borderType=cv2.BORDER_REFLECT)
    if conf["vignetting"] > 0:
        # Squared distance from the centre, 1 in the corners.
        x = np.linspace(-1, 1, width, dtype=np.float32)[None, :] ** 2
        y = np.linspace(-1, 1, height, dtype=np.float32)[:, None] ** 2
        radius2 = (x * width ** 2 + y * height ** 2) / (width ** 2 + height ** 2)
        image = image * (1 - conf["vignetting"] * radius2)[..., None]
    sigma = np.sqrt(conf["noise"] ** 2 + conf["shot_noise"] * np.clip(image, 0, None))
    image = image + sigma * rng.standard_normal(image.shape, dtype=np.float32)
    image = np.clip(image, 0, 1) ** rng.uniform(*conf["gamma"])
    return np.round(image * 255).astype(np.uint8)
