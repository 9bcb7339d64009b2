"""Pictures for people: matches coloured by epipolar error, and training curves (OpenCV, PNG)."""
import math

import cv2
import numpy as np

from .io import atomic_write

GREEN, RED = (0, 200, 0), (0, 0, 230)  # BGR
PALETTE = [(180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148), (75, 86, 140)]


def _write_png(path, image):
    with atomic_write(path) as tmp:
        ok, encoded = cv2.imencode(".png", image)
        if not ok:
            raise RuntimeError(f"Could not encode {path} as PNG.")
        tmp.write_bytes(encoded.tobytes())


def _to_bgr(image):
    image = np.asarray(image)
    if image.dtype != np.uint8:
        image = (np.clip(image, 0, 1) * 255).astype(np.uint8)
    return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image[..., ::-1].copy()


def plot_matches(path, image0, image1, kpts0, kpts1, errors, threshold, title=None, max_lines=400):
    """Side-by-side images with match lines: green where ``errors`` < ``threshold``, red above.

    image0/1: uint8 gray [H, W] or RGB; kpts0/1: [M, 2] pixels; errors: [M] (e.g. squared symmetric
    epipolar distance in normalised coordinates). Draws at most ``max_lines`` (evenly subsampled).
    """
    left, right = _to_bgr(image0), _to_bgr(image1)
    height = max(left.shape[0], right.shape[0])
    gap = 10
    canvas = np.full((height + 30, left.shape[1] + gap + right.shape[1], 3), 255, np.uint8)
    canvas[30:30 + left.shape[0], :left.shape[1]] = left
    canvas[30:30 + right.shape[0], left.shape[1] + gap:] = right
    errors = np.asarray(errors, np.float64)
    correct = errors < threshold
    order = np.arange(len(errors))
    if len(order) > max_lines:
        order = order[np.linspace(0, len(order) - 1, max_lines).astype(int)]
    offset = np.array([left.shape[1] + gap, 30.0])
    for i in order:
        p0 = tuple(int(round(v)) for v in np.asarray(kpts0[i]) + [0, 30])
        p1 = tuple(int(round(v)) for v in np.asarray(kpts1[i]) + offset)
        colour = GREEN if correct[i] else RED
        cv2.line(canvas, p0, p1, colour, 1, cv2.LINE_AA)
        cv2.circle(canvas, p0, 2, colour, -1, cv2.LINE_AA)
        cv2.circle(canvas, p1, 2, colour, -1, cv2.LINE_AA)
    share = 100 * correct.mean() if len(correct) else 0.0
    caption = f"{title + ': ' if title else ''}{len(errors)} matches, {share:.1f}% below {threshold:g}"
    cv2.putText(canvas, caption, (8, 21), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    _write_png(path, canvas)


def _ticks(low, high, count=5):
    span = high - low if high > low else 1.0
    step = 10 ** math.floor(math.log10(span / count))
    step *= min((m for m in (1, 2, 5, 10) if span / (step * m) <= count), default=10)
    return np.arange(math.ceil(low / step) * step, high + step * 1e-9, step)


def plot_curves(path, series, title="", xlabel="step", size=(900, 540), log_y=False):
    """Line plot of ``series`` {label: (x [N], y [N])} with axes, ticks and a legend."""
    width, height = size
    margin_left, margin_right, margin_top, margin_bottom = 80, 20, 40, 50
    canvas = np.full((height, width, 3), 255, np.uint8)
    finite = [(np.asarray(x, float), np.asarray(y, float)) for x, y in series.values()]
    xs = np.concatenate([x for x, _ in finite]) if finite else np.zeros(1)
    ys = np.concatenate([y for _, y in finite]) if finite else np.zeros(1)
    keep = np.isfinite(ys) & (ys > 0 if log_y else True)
    ys_t = np.log10(ys[keep]) if log_y else ys[keep]
    x_low, x_high = (xs.min(), xs.max()) if xs.size else (0, 1)
    y_low, y_high = (ys_t.min(), ys_t.max()) if ys_t.size else (0, 1)
    if x_high == x_low:
        x_high = x_low + 1
    if y_high == y_low:
        y_low, y_high = y_low - 0.5, y_high + 0.5
    plot_w, plot_h = width - margin_left - margin_right, height - margin_top - margin_bottom

    def to_px(x, y):
        y = np.log10(np.maximum(y, 1e-30)) if log_y else y
        return (margin_left + (x - x_low) / (x_high - x_low) * plot_w,
                margin_top + (1 - (y - y_low) / (y_high - y_low)) * plot_h)

    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.rectangle(canvas, (margin_left, margin_top), (margin_left + plot_w, margin_top + plot_h), (0, 0, 0), 1)
    for tick in _ticks(x_low, x_high):
        px = int(to_px(tick, 10 ** y_low if log_y else y_low)[0])
        cv2.line(canvas, (px, margin_top + plot_h), (px, margin_top + plot_h + 5), (0, 0, 0), 1)
        cv2.putText(canvas, f"{tick:g}", (px - 15, margin_top + plot_h + 20), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for tick in _ticks(y_low, y_high):
        py = int(margin_top + (1 - (tick - y_low) / (y_high - y_low)) * plot_h)
        cv2.line(canvas, (margin_left - 5, py), (margin_left + plot_w, py), (225, 225, 225), 1)
        label = f"{10 ** tick:.3g}" if log_y else f"{tick:g}"
        cv2.putText(canvas, label, (5, py + 4), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for index, (label, (x, y)) in enumerate(series.items()):
        colour = PALETTE[index % len(PALETTE)]
        x, y = np.asarray(x, float), np.asarray(y, float)
        valid = np.isfinite(y) & (y > 0 if log_y else True)
        points = np.array([to_px(a, b) for a, b in zip(x[valid], y[valid])], np.int32).reshape(-1, 1, 2)
        if len(points) > 1:
            cv2.polylines(canvas, [points], False, colour, 2, cv2.LINE_AA)
        elif len(points) == 1:
            cv2.circle(canvas, tuple(points[0, 0]), 3, colour, -1)
        cv2.line(canvas, (margin_left + 10, margin_top + 15 + 20 * index), (margin_left + 35, margin_top + 15 + 20 * index),
                 colour, 2)
        cv2.putText(canvas, label, (margin_left + 42, margin_top + 20 + 20 * index), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, title, (margin_left, 25), font, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, xlabel, (margin_left + plot_w // 2 - 20, height - 12), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    _write_png(path, canvas)


def plot_bars(path, values, title="", size=(900, None)):
    """Horizontal grouped bars: ``values`` {row label: {series label: value in [0, 100] or None}}."""
    series = list(dict.fromkeys(s for row in values.values() for s in row))
    bar, gap, margin_left, margin_top = 14, 10, 190, 40 + 20 * len(series)
    width = size[0]
    height = size[1] or margin_top + len(values) * (len(series) * bar + gap) + 40
    plot_w = width - margin_left - 60
    canvas = np.full((height, width, 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for tick in range(0, 101, 20):
        px = margin_left + int(tick / 100 * plot_w)
        cv2.line(canvas, (px, margin_top - 5), (px, height - 30), (225, 225, 225), 1)
        cv2.putText(canvas, str(tick), (px - 10, height - 12), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    y = margin_top
    for row, row_values in values.items():
        cv2.putText(canvas, row, (5, y + len(series) * bar // 2 + 5), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        for index, label in enumerate(series):
            value = row_values.get(label)
            if value is not None:
                right = margin_left + int(max(min(value, 100), 0) / 100 * plot_w)
                cv2.rectangle(canvas, (margin_left, y), (right, y + bar - 2), PALETTE[index % len(PALETTE)], -1)
                cv2.putText(canvas, f"{value:.1f}", (right + 4, y + bar - 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
            y += bar
        y += gap
    for index, label in enumerate(series):
        cv2.rectangle(canvas, (margin_left, 30 + 20 * index), (margin_left + 25, 42 + 20 * index),
                      PALETTE[index % len(PALETTE)], -1)
        cv2.putText(canvas, label, (margin_left + 32, 41 + 20 * index), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, title, (5, 20), font, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    _write_png(path, canvas)
