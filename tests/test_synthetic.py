"""The synthetic renderer: determinism, exact geometry, photometric consistency, pairs and domains."""
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from scenes import CONFIGS, small_config
from scenes_hloc.config import ConfigError
from scenes_hloc.data import synthetic
from scenes_hloc.data.depth import relative_transform
from scenes_hloc.geometry import warp_points_with_depth
from scenes_hloc.io.colmap import posed_images, read_model
from scenes_hloc.io.pairs import parse_pairs

# Without exposure jitter and noise, corresponding pixels must agree up to resampling.
CLEAN_SENSOR = {"sensor": {"noise": 0.0, "exposure": [1.0, 1.0]}}


@pytest.fixture(scope="module")
def indoor(tmp_path_factory):
    return synthetic.main(small_config("synth_indoor", **CLEAN_SENSOR), tmp_path_factory.mktemp("indoor"))


@pytest.fixture(scope="module")
def drone(tmp_path_factory):
    return synthetic.main(small_config("synth_drone"), tmp_path_factory.mktemp("drone"))


def load_view(root, name, images):
    grey = cv2.cvtColor(cv2.imread(str(root / "images" / name)), cv2.COLOR_BGR2GRAY).astype(np.float32)
    depth = np.load(root / "depth" / (Path(name).stem + ".npy"))
    return grey, depth, images[name]


def all_pixels(depth):
    v, u = np.mgrid[:depth.shape[0], :depth.shape[1]]
    return np.stack([u.ravel(), v.ravel()], -1).astype(np.float64)


def bilinear(image, points):
    x, y = (points[:, i:i + 1].astype(np.float32) for i in (0, 1))
    return cv2.remap(image, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)[:, 0].astype(np.float64)


def test_writes_a_complete_collection(indoor):
    names = sorted(p.name for p in (indoor / "images").iterdir())
    assert names == [f"{i:06d}.png" for i in range(16)]
    assert sorted(p.stem for p in (indoor / "depth").iterdir()) == [Path(n).stem for n in names]
    images = posed_images(read_model(indoor / "sparse"))
    assert sorted(images) == names
    conf = synthetic.load_config(small_config("synth_indoor"))
    for info in images.values():
        np.testing.assert_allclose(info["K"], synthetic.intrinsics(conf), atol=1e-9)
        assert info["size"] == (160, 120)
    depth = np.load(indoor / "depth" / "000000.npy")
    assert depth.dtype == np.float32 and depth.shape == (120, 160) and (depth > 0).all()


def test_same_seed_same_bytes_other_seed_differs(indoor, tmp_path):
    again = synthetic.main(small_config("synth_indoor", **CLEAN_SENSOR), tmp_path / "again")
    other = synthetic.main(small_config("synth_indoor", **CLEAN_SENSOR), tmp_path / "other", num_images=4, seed=1)
    for folder in ("images", "depth"):
        for path in (indoor / folder).iterdir():
            assert path.read_bytes() == (again / folder / path.name).read_bytes(), path.name
    for name in ("pairs-train.txt", "pairs-test.txt"):
        assert (indoor / name).read_text() == (again / name).read_text()
    assert (indoor / "images" / "000000.png").read_bytes() != (other / "images" / "000000.png").read_bytes()


def test_a_finished_render_is_reused_and_another_configuration_refused(indoor):
    written = (indoor / "sparse" / "images.bin").stat().st_mtime_ns
    assert synthetic.main(small_config("synth_indoor", **CLEAN_SENSOR), indoor) == indoor
    assert (indoor / "sparse" / "images.bin").stat().st_mtime_ns == written
    with pytest.raises(synthetic.ConfigError, match=r"config\.yaml was made with another configuration "
                                                    r"\(num_images: \d+ -> 4; seed: \d+ -> 1\)"):
        synthetic.main(small_config("synth_indoor", **CLEAN_SENSOR), indoor, num_images=4, seed=1)


def test_a_collection_records_the_libraries_that_rendered_it_and_a_reuse_by_others_warns(tmp_path, package_log):
    root = synthetic.main(small_config("synth_indoor"), tmp_path / "room", num_images=4)
    record = root / "libraries.json"
    assert json.loads(record.read_text()) == {"opencv": cv2.__version__, "numpy": np.__version__}
    written = (root / "images" / "000000.png").stat().st_mtime_ns
    package_log.clear()
    synthetic.main(small_config("synth_indoor"), root, num_images=4)
    assert "made with" not in package_log.text
    record.write_text(json.dumps({"opencv": "4.0.0", "numpy": np.__version__}))
    assert synthetic.main(small_config("synth_indoor"), root, num_images=4) == root
    assert f"made with opencv 4.0.0 (this install: {cv2.__version__})" in package_log.text
    assert "numpy" not in package_log.text
    assert (root / "images" / "000000.png").stat().st_mtime_ns == written  # kept as it is, not rendered again


def test_supersampling_keeps_depth_and_registration(tmp_path):
    plain = synthetic.main(small_config("synth_indoor", **CLEAN_SENSOR), tmp_path / "plain", num_images=4)
    fine = synthetic.main(dict(small_config("synth_indoor", **CLEAN_SENSOR), supersample=2), tmp_path / "fine",
                          num_images=4)
    for name in ("000000", "000003"):
        assert (plain / "depth" / f"{name}.npy").read_bytes() == (fine / "depth" / f"{name}.npy").read_bytes()
        # Anti-aliasing changes texture near the Nyquist limit, so compare slightly smoothed images.
        plain_image, fine_image = (cv2.GaussianBlur(cv2.imread(str(root / "images" / f"{name}.png")).astype(np.float32),
                                                    (0, 0), 1.0) for root in (plain, fine))
        difference = np.abs(plain_image - fine_image).mean()
        assert difference < 0.6 * np.abs(plain_image - np.roll(fine_image, 1, axis=1)).mean()


def test_depth_agrees_with_poses_both_ways(indoor):
    """Warp image0 pixels into image1 by depth0, read depth1 there, warp back: the same pixel."""
    images = posed_images(read_model(indoor / "sparse"))
    errors = []
    for name0, name1 in parse_pairs(indoor / "pairs-train.txt"):
        _, depth0, info0 = load_view(indoor, name0, images)
        _, depth1, info1 = load_view(indoor, name1, images)
        T = relative_transform(info0, info1)
        kpts0 = all_pixels(depth0)
        kpts1, valid = warp_points_with_depth(kpts0, depth0, info0["K"], info1["K"], T, depth1=depth1)
        kpts0, kpts1 = kpts0[valid.numpy()], kpts1.numpy()[valid.numpy()]
        # Inverse depth is affine in the pixel on each plane, so bilinear lookup of it is exact there.
        z1 = 1 / bilinear(1 / depth1, kpts1)
        points1 = np.c_[kpts1, np.ones(len(kpts1))] @ np.linalg.inv(info1["K"]).T * z1[:, None]
        back = (points1 - T[:3, 3]) @ T[:3, :3] @ info0["K"].T
        errors.append(np.linalg.norm(back[:, :2] / back[:, 2:] - kpts0, axis=1))
    errors = np.concatenate(errors)
    assert len(errors) > 10000
    # Only pixels whose 2x2 neighbourhood in image1 straddles a depth edge may miss.
    assert np.median(errors) < 1e-4
    assert np.mean(errors < 1e-2) > 0.95


def test_correspondences_are_photometrically_consistent(indoor):
    images = posed_images(read_model(indoor / "sparse"))
    differences, misaligned = [], []
    for name0, name1 in parse_pairs(indoor / "pairs-train.txt"):
        grey0, depth0, info0 = load_view(indoor, name0, images)
        grey1, depth1, info1 = load_view(indoor, name1, images)
        kpts0 = all_pixels(depth0)
        T = relative_transform(info0, info1)
        kpts1, valid = warp_points_with_depth(kpts0, depth0, info0["K"], info1["K"], T, depth1=depth1)
        kpts0, kpts1 = kpts0[valid.numpy()].astype(int), kpts1.numpy()[valid.numpy()]
        intensity0 = grey0[kpts0[:, 1], kpts0[:, 0]]
        differences.append(np.abs(bilinear(grey1, kpts1) - intensity0))
        misaligned.append(np.abs(bilinear(grey1, kpts1 + [3, 0]) - intensity0))
    differences, misaligned = np.concatenate(differences), np.concatenate(misaligned)
    # Grey levels out of 255; residuals come from mip levels and bilinear resampling, not geometry.
    assert np.median(differences) < 3
    assert np.mean(differences < 10) > 0.9
    assert np.median(misaligned) > 3 * np.median(differences)


def true_overlap(root, name0, name1, images):
    """Full-resolution overlap (the renderer's is on a grid), min of both directions."""
    shares = []
    for a, b in ((name0, name1), (name1, name0)):
        _, depth_a, info_a = load_view(root, a, images)
        _, depth_b, info_b = load_view(root, b, images)
        T = relative_transform(info_a, info_b)
        _, valid = warp_points_with_depth(all_pixels(depth_a), depth_a, info_a["K"], info_b["K"], T, depth1=depth_b)
        shares.append(valid.numpy().mean())
    return min(shares)


def test_pairs_lie_in_the_overlap_range_and_splits_are_disjoint(indoor):
    conf = synthetic.load_config(small_config("synth_indoor"))
    low, high = conf["overlap_range"]
    images = posed_images(read_model(indoor / "sparse"))
    members = {}
    for split in ("train", "test"):
        text = (indoor / f"pairs-{split}.txt").read_text()
        assert text.endswith("\n") and "" not in text[:-1].split("\n"), "blank line in pairs file"
        pairs = parse_pairs(indoor / f"pairs-{split}.txt")
        assert len(pairs) >= 5
        assert len({frozenset(p) for p in pairs}) == len(pairs) and all(a != b for a, b in pairs)
        for name0, name1 in pairs:
            # Tolerance for the renderer's sampling grid against this full-resolution count.
            assert low - 0.03 <= true_overlap(indoor, name0, name1, images) <= high + 0.03, (name0, name1)
        members[split] = {name for pair in pairs for name in pair}
    assert not members["train"] & members["test"]
    # Each split is one contiguous trajectory: train takes the first half of the images.
    assert max(members["train"]) < min(members["test"])


def test_validation_trajectory_is_a_third_disjoint_split(tmp_path):
    conf = small_config("synth_indoor", num_images=24, **CLEAN_SENSOR)
    conf.update(test_fraction=0.25, val_fraction=0.25)
    root = synthetic.main(conf, tmp_path / "val")
    members = {split: {n for pair in parse_pairs(root / f"pairs-{split}.txt") for n in pair}
               for split in ("train", "test", "val")}
    assert all(members.values())
    # train, test and validation follow one another: 12, 6 and 6 images of three trajectories
    assert max(members["train"]) < min(members["test"]) <= max(members["test"]) < min(members["val"])
    assert max(members["val"]) <= "000023.png" and min(members["val"]) >= "000018.png"
    with pytest.raises(ConfigError, match="val_fraction"):
        synthetic.load_config({**conf, "val_fraction": 0.8})


def image_statistics(root):
    """Per image: mean grey level and contrast-normalised detail (mean |Laplacian| of the smoothed image / std)."""
    brightness, sharpness = [], []
    for path in sorted((root / "images").iterdir()):
        grey = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2GRAY).astype(np.float32)
        # Smooth first, so sensor noise doesn't count as detail.
        smooth = cv2.GaussianBlur(grey, (0, 0), 1.0)
        brightness.append(grey.mean())
        sharpness.append(np.abs(cv2.Laplacian(smooth, cv2.CV_32F)).mean() / (smooth.std() + 1e-6))
    return np.array(brightness), np.array(sharpness)


def test_drone_domain_is_darker(indoor, drone):
    assert image_statistics(drone)[0].mean() < 0.6 * image_statistics(indoor)[0].mean()


def test_drone_motion_blur_softens_the_same_views(drone, tmp_path):
    still = synthetic.main(small_config("synth_drone", sensor={"shutter": 0.0}), tmp_path / "still")
    blurred_sharpness, still_sharpness = image_statistics(drone)[1], image_statistics(still)[1]
    assert np.mean(blurred_sharpness < still_sharpness) > 0.8
    assert blurred_sharpness.mean() < 0.9 * still_sharpness.mean()


def test_bare_hall_keeps_little_fine_detail(drone, tmp_path):
    bare = synthetic.main(small_config("synth_drone_bare"), tmp_path / "bare")
    # 0.71 at this 160x120 size (0.61 at 320x240): the box edges stay, the photo detail goes
    assert image_statistics(bare)[1].mean() < 0.8 * image_statistics(drone)[1].mean()


def test_domains_use_disjoint_photo_sets():
    photos = [set(synthetic.load_config(CONFIGS / f"{name}.yaml")["scene"]["photos"])
              for name in ("synth_indoor", "synth_drone")]
    assert photos[0] and photos[1] and not photos[0] & photos[1]


def test_unknown_config_key_names_key_and_file(tmp_path):
    path = tmp_path / "typo.yaml"
    path.write_text("scene:\n  num_boxs: 3\n")
    with pytest.raises(synthetic.ConfigError, match=r"typo\.yaml.*'scene\.num_boxs'"):
        synthetic.main(path, tmp_path / "out")
    with pytest.raises(synthetic.ConfigError, match="overlap_range"):
        synthetic.load_config({"overlap_range": [0.8, 0.2]})
    with pytest.raises(synthetic.ConfigError, match="scene.photos"):
        synthetic.load_config({"scene": {"photos": ["cat"]}})
    with pytest.raises(synthetic.ConfigError, match="'focal' must be"):
        synthetic.load_config({"focal": "wide"})
    assert not (tmp_path / "out").exists()
