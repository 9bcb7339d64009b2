"""Pictures for people: the bar chart's bars are as long as their values."""
import cv2
import numpy as np

from scenes_hloc.viz import PALETTE, plot_bars


def test_bar_lengths_follow_the_values(tmp_path):
    path = tmp_path / "bars.png"
    plot_bars(path, {"half": {"auc": 50.0}, "full": {"auc": 100.0}, "absent": {"auc": None}}, title="t")
    image = cv2.imread(str(path))
    colour = np.array(PALETTE[0])
    rows = [np.flatnonzero((image[y] == colour).all(axis=1)) for y in range(image.shape[0])]
    lengths = sorted({int(r.max() - r.min() + 1) for r in rows if len(r) > 30})  # bars, not the legend swatch
    assert len(lengths) == 2, lengths
    assert abs(lengths[1] / lengths[0] - 2.0) < 0.02, lengths
