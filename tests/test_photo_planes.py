"""Photo planes: photographs as textured planes seen by random cameras, written as posed collections with depth."""
import json

import cv2
import numpy as np
import pytest

from scenes_hloc.data import photo_planes
from scenes_hloc.data.prepare import library_versions, recorded_libraries
from scenes_hloc.data.depth import depth_path, read_depth, relative_transform
from scenes_hloc.geometry import warp_points_with_depth
from scenes_hloc.io.colmap import posed_images, read_model
from scenes_hloc.io.pairs import parse_pairs


@pytest.fixture(scope="module")
def planes(tmp_path_factory):
    output = tmp_path_factory.mktemp("planes")
    return photo_planes.main({"views_per_photo": 3}, "skimage", output)


def test_views_are_the_photographs_at_their_poses_and_depths(planes):
    images = posed_images(read_model(planes / "sparse"))
    pairs = parse_pairs(planes / "pairs-train.txt")
    num_photos = len(photo_planes.SKIMAGE_PHOTOS)
    assert len(images) == 3 * num_photos and 6 <= len(pairs) <= 3 * (num_photos - 2)
    ys, xs = np.mgrid[4:240:4, 4:320:4]
    grid = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    correlations = []
    for name0, name1 in pairs:
        assert name0.rsplit("_", 1)[0] == name1.rsplit("_", 1)[0]  # views of one photograph
        depth0, depth1 = read_depth(depth_path(planes, name0)), read_depth(depth_path(planes, name1))
        assert (depth0 > 0).all()  # every pixel sees the plane
        info0, info1 = images[name0], images[name1]
        warped, valid = warp_points_with_depth(grid, depth0, info0["K"], info1["K"],
                                               relative_transform(info0, info1), depth1, 0.01)
        # the depth warp is the plane's homography between the two views
        H = [photo_planes.plane_homography(i["K"], i["R"], i["t"]) for i in (info0, info1)]
        mapped = np.c_[grid, np.ones(len(grid))] @ (H[1] @ np.linalg.inv(H[0])).T
        mapped = mapped[:, :2] / mapped[:, 2:]
        inside = valid.numpy()
        assert inside.mean() > 0.25  # min_overlap 0.3, counted on another grid
        # nearest-pixel depth sampling: within a pixel of the exact homography
        assert np.abs(warped.numpy()[inside] - mapped[inside]).max() < 1.0
        # and the images agree where it maps, to the pixel: their fine detail (Laplacian of a σ 1 blur) correlates
        # (a 3 % focal error in the rendering alone drops the median from 0.95 to 0.14)
        detail0, detail1 = (cv2.Laplacian(cv2.GaussianBlur(cv2.imread(str(planes / "images" / n), cv2.IMREAD_GRAYSCALE)
                                                            .astype(np.float32), (0, 0), 1.0), cv2.CV_32F)
                            for n in (name0, name1))
        seen = (mapped[:, 0] >= 0) & (mapped[:, 0] <= 319) & (mapped[:, 1] >= 0) & (mapped[:, 1] <= 239)
        x0, y0 = grid[seen].astype(int).T
        sampled = cv2.remap(detail1, *(mapped[seen, k].astype(np.float32)[None] for k in (0, 1)), cv2.INTER_LINEAR)[0]
        correlations.append(np.corrcoef(detail0[y0, x0], sampled)[0, 1])
    assert np.median(correlations) > 0.8 and min(correlations) > 0.5
    record = json.loads((planes / "collection.json").read_text())
    assert record["photographs"]["coffee.png"].startswith("CC0") and len(record["val_photographs"]) == 2
    assert recorded_libraries(planes) == library_versions()
    val_pairs = parse_pairs(planes / "pairs-val.txt")
    assert {p.rsplit("_", 1)[0] for pair in val_pairs for p in pair} <= {n[:-4] for n in record["val_photographs"]}


def test_bad_sources_fail_naming_what_was_found(tmp_path):
    few = tmp_path / "few"
    few.mkdir()
    cv2.imwrite(str(few / "a.png"), np.zeros((100, 100), np.uint8))
    with pytest.raises(ValueError, match=r"few holds 1 photographs; the collection needs more than the 2 held out"):
        photo_planes.main({}, few, tmp_path / "out")
    (few / "b.png").write_bytes(b"not a png")
    (few / "c.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match=r"b\.png: not an image OpenCV can read"):
        photo_planes.main({}, few, tmp_path / "out")
    with pytest.raises(ValueError, match="reduce 'distance'"):
        photo_planes.main({"distance": [5.0, 6.0]}, "skimage", tmp_path / "far")


def test_command_line_builds_a_collection_the_trainer_reads(tmp_path):
    from scenes_hloc.cli import main as cli_main
    from scenes_hloc.data.pairs_dataset import PairDataset

    output = tmp_path / "cli"
    assert cli_main(["prepare-photo-planes", "--source", "skimage", "--output", str(output), "--views", "3",
                     "--image-size", "160", "120", "--focal", "125", "--seed", "3"]) == 0
    assert json.loads((output / "collection.json").read_text())["conf"]["seed"] == 3
    pairs = parse_pairs(output / "pairs-train.txt")
    dataset = PairDataset(output / "images", pairs[:2], "depth", model=output / "sparse", depth_root=output,
                          image_size=[160, 120])
    item = dataset[0]
    assert item["image0"].shape == (1, 120, 160) and (item["depth0"] > 0).all()


def test_the_trainer_renders_a_missing_photo_plane_collection(tmp_path):
    from scenes_hloc.training import trainer

    root = tmp_path / "planes"
    conf = trainer.load_config({"data": {"train": [{"collection": str(root), "supervision": "depth", "render": {
        "config": "photo_planes", "overrides": {"source": "skimage", "views_per_photo": 2, "seed": 5}}}]}})
    trainer.render_missing_collections(conf)
    assert json.loads((root / "collection.json").read_text())["conf"]["views_per_photo"] == 2
    assert len(list((root / "images").iterdir())) == 2 * len(photo_planes.SKIMAGE_PHOTOS)


def test_a_folder_of_one_packages_photographs_takes_one_licence_and_may_hold_none_out(tmp_path):
    from scenes_hloc.training import trainer

    folder = tmp_path / "photos"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for name in ("a.png", "b.jpg"):
        cv2.imwrite(str(folder / name), cv2.GaussianBlur(rng.integers(0, 255, (300, 400, 3), np.uint8), (5, 5), 1))
    root = tmp_path / "planes"
    conf = trainer.load_config({"data": {"train": [{"collection": str(root), "supervision": "depth", "render": {
        "config": "photo_planes", "overrides": {"source": str(folder), "licence": "GPL-2+ (a package)",
                                                "views_per_photo": 3, "val_photos": 0}}}]}})
    trainer.render_missing_collections(conf)
    record = json.loads((root / "collection.json").read_text())
    assert record["photographs"] == {"a.png": "GPL-2+ (a package)", "b.jpg": "GPL-2+ (a package)"}
    assert record["val_photographs"] == [] and (root / "pairs-val.txt").read_text() == ""
    assert {name.rsplit("_", 1)[0] for pair in parse_pairs(root / "pairs-train.txt") for name in pair} == {"a", "b"}


def test_the_trainer_refuses_a_collection_on_disk_rendered_with_other_settings(planes):
    # the README's photo stage once listed prepare-photo-planes with its defaults before a finetune whose config
    # renders the planes at other settings: the finetune then trained on the wrong planes without a word
    from scenes_hloc.config import ConfigError
    from scenes_hloc.training import trainer

    def conf(views):
        return trainer.load_config({"data": {"train": [{"collection": str(planes), "supervision": "depth", "render": {
            "config": "photo_planes", "overrides": {"source": "skimage", "views_per_photo": views}}}]}})
    written = (planes / "sparse" / "images.bin").stat().st_mtime_ns
    trainer.render_missing_collections(conf(3))
    assert (planes / "sparse" / "images.bin").stat().st_mtime_ns == written
    with pytest.raises(ConfigError, match=r"collection\.json was made with another configuration "
                                          r"\(conf\.views_per_photo: 3 -> 12\)"):
        trainer.render_missing_collections(conf(12))


def test_a_finished_collection_is_reused_and_other_settings_are_refused(planes):
    from scenes_hloc.config import ConfigError

    written = (planes / "sparse" / "images.bin").stat().st_mtime_ns
    assert photo_planes.main({"views_per_photo": 3}, "skimage", planes) == planes
    assert (planes / "sparse" / "images.bin").stat().st_mtime_ns == written
    changed = r"collection\.json was made with another configuration \(conf\.views_per_photo: 3 -> 4\)"
    with pytest.raises(ConfigError, match=changed):
        photo_planes.main({"views_per_photo": 4}, "skimage", planes)
    with pytest.raises(ConfigError, match="views_per_fotograph"):
        photo_planes.main({"views_per_fotograph": 4}, "skimage", planes)
