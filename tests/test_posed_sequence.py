"""The posed-sequence collection: a rendered sequence with its poses becomes a posed collection; wrong poses are
refused against the images themselves."""
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from scenes_hloc.data import posed_sequence
from scenes_hloc.data.prepare import library_versions, recorded_libraries
from scenes_hloc.io.colmap import posed_images, read_model
from scenes_hloc.io.pairs import parse_pairs

SIZE = (640, 480)
CAMERA = posed_sequence.confs["visp_castle"]["camera"]
K = np.array([[CAMERA[0], 0, CAMERA[2]], [0, CAMERA[1], CAMERA[3]], [0, 0, 1]])
TEXELS = 900  # the plane z = 0 spans [-1.5, 1.5]^2 world units in TEXELS^2 texels
TURN_DEG = [0, 4, 8, 12, 16, 20, 24]


def texture():
    rng = np.random.default_rng(0)
    layers = [cv2.resize(rng.random((n, n)).astype(np.float32), (TEXELS, TEXELS), interpolation=cv2.INTER_CUBIC)
              for n in (12, 40, 150, 450)]
    image = sum(layers)
    return cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def look_at(turn_deg):
    """World-to-camera (R, t) of a camera 3 units from the plane's centre, turned by turn_deg about the y axis."""
    a = np.radians(turn_deg)
    centre = 3.0 * np.array([np.sin(a), 0.1, -np.cos(a)])
    forward = -centre / np.linalg.norm(centre)
    right = np.cross([0.0, 1.0, 0.0], forward)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    return R, -R @ centre


def render(plane, R, t):
    texel_to_world = np.array([[3.0 / TEXELS, 0, -1.5], [0, 3.0 / TEXELS, -1.5], [0, 0, 1]])
    H = K @ np.column_stack([R[:, 0], R[:, 1], t]) @ texel_to_world
    return cv2.warpPerspective(plane, H, SIZE, flags=cv2.INTER_AREA, borderValue=90)


def write_sequence(folder, perturb=None):
    """A sequence in ViSP's layout; ``perturb`` = (index, degrees) turns that pose file's camera by the angle."""
    (folder / "Images").mkdir(parents=True)
    (folder / "CameraPose").mkdir()
    plane = texture()
    for index, turn in enumerate(TURN_DEG, 1):
        R, t = look_at(turn)
        cv2.imwrite(str(folder / "Images" / f"Image_{index:04d}.pgm"), render(plane, R, t))
        if perturb is not None and perturb[0] == index:
            R = cv2.Rodrigues(np.radians([0.0, 0.0, perturb[1]]))[0] @ R
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        np.savetxt(folder / "CameraPose" / f"Camera_{index:03d}.txt", T)
    return folder


def conf(**changes):
    return {**posed_sequence.confs["visp_castle"], **changes}


def test_sequence_collection_keeps_the_poses_and_pairs_by_rotation(tmp_path):
    output = posed_sequence.main(write_sequence(tmp_path / "seq"), tmp_path / "collection", conf())
    summary = json.loads((output / "collection.json").read_text())
    assert recorded_libraries(output) == library_versions()
    # each image with the first later one turned by >= 10 degrees (12 - 0, 16 - 4, 20 - 8, 24 - 12)
    expected = [(1, 4), (2, 5), (3, 6), (4, 7)]
    assert parse_pairs(output / "pairs.txt") == [(f"Image_{i:04d}.png", f"Image_{j:04d}.png") for i, j in expected]
    assert summary["images"] == 7 and summary["pairs"] == 4 and summary["rendered"] is True
    assert summary["sift_epipolar_error_px"]["worst_pair"] < 0.3, summary["sift_epipolar_error_px"]

    images = posed_images(read_model(output / "sparse"))
    for index, turn in enumerate(TURN_DEG, 1):
        R, t = look_at(turn)
        image = images[f"Image_{index:04d}.png"]
        np.testing.assert_allclose(image["R"], R, atol=1e-9)
        np.testing.assert_allclose(image["t"], t, atol=1e-9)
        np.testing.assert_allclose(image["K"], K, atol=1e-9)
    assert posed_sequence.main(tmp_path / "missing", output, conf()) == output  # a complete collection is kept


def test_wrong_pose_is_refused_naming_the_images_and_pose_files(tmp_path):
    source = write_sequence(tmp_path / "seq", perturb=(5, 2.0))
    with pytest.raises(ValueError, match=r"Image_0002.pgm / Image_0005.pgm.*Camera_002.txt / Camera_005.txt"):
        posed_sequence.main(source, tmp_path / "collection", conf())
    assert not (tmp_path / "collection" / "collection.json").exists()


def test_bad_sequences_are_refused(tmp_path):
    source = write_sequence(tmp_path / "seq")
    (source / "CameraPose" / "Camera_007.txt").unlink()
    with pytest.raises(ValueError, match="7 and 6"):
        posed_sequence.main(source, tmp_path / "a", conf())
    (source / "CameraPose" / "Camera_007.txt").write_text("1 0 0 0\n0 2 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(ValueError, match="Camera_007.txt: the upper-left 3x3 block is not a rotation"):
        posed_sequence.main(source, tmp_path / "b", conf())
    (source / "CameraPose" / "Camera_007.txt").write_text("1 0 0\n")
    with pytest.raises(ValueError, match="Camera_007.txt: expected a 4x4"):
        posed_sequence.main(source, tmp_path / "c", conf())
    (source / "CameraPose" / "Camera_007.txt").write_text((source / "CameraPose" / "Camera_006.txt").read_text())
    (source / "Images" / "Image_0007.pgm").write_bytes(b"not an image")
    with pytest.raises(ValueError, match=r"Could not decode image .*Image_0007\.pgm"):
        posed_sequence.main(source, tmp_path / "e", conf())
    cv2.imwrite(str(source / "Images" / "Image_0007.pgm"), np.zeros((240, 320), np.uint8))
    with pytest.raises(ValueError, match=r"Image_0007.pgm: size \(320, 240\), expected \(640, 480\)"):
        posed_sequence.main(source, tmp_path / "f", conf())
    with pytest.raises(ValueError, match="no two images whose viewing directions differ by 90"):
        posed_sequence.main(write_sequence(tmp_path / "seq2"), tmp_path / "d", conf(pair_rotation_deg=90.0))


def test_command_line_builds_the_collection(tmp_path):
    command = [sys.executable, "-m", "scenes_hloc.cli", "prepare-posed-sequence", "--source",
               str(write_sequence(tmp_path / "seq")), "--output", str(tmp_path / "collection")]
    done = subprocess.run(command, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert json.loads((tmp_path / "collection" / "collection.json").read_text())["pairs"] == 4
