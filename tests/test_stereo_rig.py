"""The stereo-rig collection: a rig calibrated from rendered chessboard photographs gets its true poses back."""
import json

import cv2
import numpy as np
import pytest

from scenes_hloc.data import stereo_rig
from scenes_hloc.data.prepare import library_versions, recorded_libraries
from scenes_hloc.io.colmap import posed_images, read_model
from scenes_hloc.io.pairs import parse_pairs

SIZE = (640, 480)
BOARD = [9, 6]
SQUARE_PX = 40  # texels per board square
K0 = np.array([[520.0, 0, 322.0], [0, 518.0, 241.0], [0, 0, 1]])
K1 = np.array([[505.0, 0, 316.0], [0, 507.0, 236.0], [0, 0, 1]])
RIG_R = cv2.Rodrigues(np.radians([0.5, -3.0, 1.0]))[0]
RIG_T = np.array([-2.5, 0.1, 0.2])  # board squares


def board_texture():
    """Grey board: (columns + 1) x (rows + 1) squares inside a one-square white margin."""
    columns, rows = BOARD[0] + 1, BOARD[1] + 1
    squares = (np.add.outer(np.arange(rows + 2), np.arange(columns + 2)) % 2 == 0) * 255
    squares[[0, -1], :] = 255
    squares[:, [0, -1]] = 255
    return np.kron(squares, np.ones((SQUARE_PX, SQUARE_PX))).astype(np.uint8)


def render(K, R, t):
    """The board seen by camera (K, R, t), with its first inner corner at the board origin."""
    origin = 2 * SQUARE_PX - 0.5  # the first inner corner, between texels (pixel centres at integers)
    texel_to_board = np.array([[1 / SQUARE_PX, 0, -origin / SQUARE_PX], [0, 1 / SQUARE_PX, -origin / SQUARE_PX],
                               [0, 0, 1]])
    H = K @ np.column_stack([R[:, 0], R[:, 1], t]) @ texel_to_board
    return cv2.warpPerspective(board_texture(), H, SIZE, flags=cv2.INTER_AREA, borderValue=150)


def board_poses(count):
    """Left camera from board: the board 14-18 squares away, tilted by up to 25 degrees."""
    rng = np.random.default_rng(0)
    for _ in range(count):
        R = cv2.Rodrigues(np.radians(rng.uniform(-25, 25, 3) * [1, 1, 0.4]))[0]
        centre = np.array([BOARD[0] - 1, BOARD[1] - 1, 0]) / 2
        t = np.array([rng.uniform(-1.5, 1.5), rng.uniform(-1, 1), rng.uniform(14, 18)]) - R @ centre
        yield R, t


def write_rig(folder, count=8, blank_right=None):
    folder.mkdir(parents=True, exist_ok=True)
    for index, (R, t) in enumerate(board_poses(count), 1):
        cv2.imwrite(str(folder / f"left{index:02d}.jpg"), render(K0, R, t), [cv2.IMWRITE_JPEG_QUALITY, 95])
        right = render(K1, RIG_R @ R, RIG_R @ t + RIG_T)
        if index == blank_right:
            right[:] = 150
        cv2.imwrite(str(folder / f"right{index:02d}.jpg"), right, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return folder


def rotation_deg(R):
    return np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


def test_calibrated_rig_collection_has_the_true_relative_pose(tmp_path):
    source = write_rig(tmp_path / "photos")
    output = stereo_rig.main(source, tmp_path / "collection")
    summary = json.loads((output / "collection.json").read_text())
    assert summary["pairs"] == 8 and summary["rms_px"]["rig"] < 0.3, summary
    assert summary["corner_epipolar_error_px"]["median"] < 0.2, summary
    assert recorded_libraries(output) == library_versions()

    images = posed_images(read_model(output / "sparse"))
    pairs = parse_pairs(output / "pairs.txt")
    assert pairs == [(f"left{i:02d}.png", f"right{i:02d}.png") for i in range(1, 9)]
    for name0, name1 in pairs:
        a, b = images[name0], images[name1]
        R = b["R"] @ a["R"].T
        t = b["t"] - R @ a["t"]
        assert rotation_deg(R @ RIG_R.T) < 0.1, (name0, rotation_deg(R @ RIG_R.T))
        cosine = t @ RIG_T / np.linalg.norm(t) / np.linalg.norm(RIG_T)
        assert np.degrees(np.arccos(min(cosine, 1.0))) < 1.0, (name0, t)  # measured 0.7
        for name in (name0, name1):
            assert cv2.imread(str(output / "images" / name), cv2.IMREAD_GRAYSCALE).shape == SIZE[::-1]
    # undistortion keeps the calibrated pinhole cameras close to the true ones
    assert abs(images["left01.png"]["K"][0, 0] - K0[0, 0]) < 0.03 * K0[0, 0]


def test_a_photograph_without_the_board_is_named_and_nothing_is_written(tmp_path):
    source = write_rig(tmp_path / "photos", count=4, blank_right=3)
    with pytest.raises(ValueError, match=r"right03\.jpg: no 9x6-corner board found"):
        stereo_rig.main(source, tmp_path / "collection")
    assert not (tmp_path / "collection").exists()


def test_unequal_left_and_right_counts_are_refused(tmp_path):
    source = write_rig(tmp_path / "photos", count=3)
    (source / "right03.jpg").unlink()
    with pytest.raises(ValueError, match=r"found 3 and 2"):
        stereo_rig.main(source, tmp_path / "collection")


def test_an_image_of_another_size_is_named(tmp_path):
    source = write_rig(tmp_path / "photos", count=3)
    image = cv2.imread(str(source / "left02.jpg"))
    cv2.imwrite(str(source / "left02.jpg"), cv2.resize(image, (320, 240)))
    with pytest.raises(ValueError, match=r"left02\.jpg: size \(320, 240\), expected \(640, 480\) like left01\.jpg"):
        stereo_rig.main(source, tmp_path / "collection")
    assert not (tmp_path / "collection").exists()
