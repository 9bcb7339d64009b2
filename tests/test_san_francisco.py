import cv2
import numpy as np
import pytest
import yaml

from scenes_hloc.data import san_francisco as sf
from scenes_hloc.io.colmap import posed_images, read_model
from scenes_hloc.io.pairs import parse_pairs

LAT0, LON0, ALT0 = 37.7749, -122.4194, 12.0


def metres_to_gps(east, north):
    """WGS84 latitude/longitude of a local east/north offset from (LAT0, LON0), for the fixture."""
    a, e2 = 6378137.0, 6.69437999014e-3
    phi = np.deg2rad(LAT0)
    meridian = a * (1 - e2) / (1 - e2 * np.sin(phi) ** 2) ** 1.5
    prime_vertical = a / np.sqrt(1 - e2 * np.sin(phi) ** 2)
    return LAT0 + np.rad2deg(north / meridian), LON0 + np.rad2deg(east / (prime_vertical * np.cos(phi)))


# One straight drive north along a street. Cameras facing east (heading 90) see the east wall of the
# street box 10 m away; two of them dy apart see it shifted by dy * fx / 10 px and the road beside the
# car shifted more: north = 0/1 m -> ~0.9 (too similar), 0/7 m and 1/7 m -> ~0.5 (kept), 30 m away ->
# nothing. The west-facing camera looks at the other wall: no overlap with any east-facing one.
# (name, north [m], heading, stored at 1280x960 and resized, or at 640x480 and copied)
ROWS = [("east_00.png", 0.0, 90.0, True), ("west_00.jpg", 0.0, 270.0, False), ("east_01.png", 1.0, 90.0, True),
        ("east_07.png", 7.0, 90.0, True), ("east_30.png", 30.0, 90.0, True)]
EXPECTED_PAIRS = {frozenset(("east_00.png", "east_07.png")), frozenset(("east_01.png", "east_07.png"))}
BLOB_ORIGINAL = np.array([900.0, 300.0])  # a pixel of the 1280x960 originals


def blob_image(width, height, centre):
    ys, xs = np.mgrid[0:height, 0:width]
    blob = np.exp(-((xs - centre[0]) ** 2 + (ys - centre[1]) ** 2) / (2 * 3.0 ** 2))
    return np.repeat(np.round(20 + 200 * blob).astype(np.uint8)[..., None], 3, -1)


def write_fixture(root, rows=ROWS, header=",".join(sf.COLUMNS)):
    (root / "db").mkdir(parents=True)
    lines = [header]
    for name, north, heading, large in rows:
        width, height, focal = (1280, 960, 640.0) if large else (640, 480, 320.0)
        cv2.imwrite(str(root / "db" / name), blob_image(width, height, BLOB_ORIGINAL * width / 1280))
        latitude, longitude = (float(v) for v in metres_to_gps(0.0, north))
        lines.append(f"{name},drive0,{latitude!r},{longitude!r},{ALT0},{heading},0.0,{focal},{focal},"
                     f"{(width - 1) / 2},{(height - 1) / 2}")
    (root / "poses.csv").write_text("\n".join(lines) + "\n")
    return root / "db", root / "poses.csv"


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    root = tmp_path_factory.mktemp("sf")
    image_dir, poses = write_fixture(root)
    return sf.main(image_dir, poses, root / "prepared", grid_step=8), image_dir


def test_images_are_resized_to_640_unpadded_and_k_follows(prepared):
    output, image_dir = prepared
    images = posed_images(read_model(output / "sparse"))
    assert set(images) == {name for name, *_ in ROWS}
    for name, _, _, large in ROWS:
        stored = cv2.imread(str(output / "images" / name))
        assert stored.shape == (480, 640, 3) and images[name]["size"] == (640, 480)
        np.testing.assert_allclose(images[name]["K"], [[320, 0, 319.5], [0, 320, 239.5], [0, 0, 1]], atol=1e-9)
        if not large:
            assert (output / "images" / name).read_bytes() == (image_dir / name).read_bytes()
    # The blob keeps its place under the pixel-centre rule: (u + 0.5) / 2 - 0.5.
    stored = cv2.imread(str(output / "images" / "east_00.png"), cv2.IMREAD_GRAYSCALE).astype(float) - 20
    expected = (BLOB_ORIGINAL + 0.5) / 2 - 0.5
    ys, xs = np.mgrid[0:480, 0:640]
    window = (np.abs(xs - expected[0]) < 8) & (np.abs(ys - expected[1]) < 8)
    centroid = np.array([(stored * xs)[window].sum(), (stored * ys)[window].sum()]) / stored[window].sum()
    np.testing.assert_allclose(centroid, expected, atol=0.1)
    config = yaml.safe_load((output / "config.yaml").read_text())
    assert config["pad_to"] == [640, 640] and config["pose_source"] == "gps"


def test_gps_poses_project_in_east_north_up(prepared):
    output, _ = prepared
    reconstruction = read_model(output / "sparse")
    image = next(i for i in reconstruction.images.values() if i.name == "east_00.png")
    camera = reconstruction.cameras[image.camera_id]
    centre = image.projection_center()
    # Heading 90 looks east, so north is to the camera's left and up is up in the image.
    for offset, expected in (([10.0, 0, 0], [319.5, 239.5]), ([10.0, 2.0, 1.0], [319.5 - 64, 239.5 - 32])):
        projected = camera.img_from_cam(image.cam_from_world() * (centre + offset)) - 0.5
        np.testing.assert_allclose(projected.ravel(), expected, atol=1e-6)
    east_07 = next(i for i in reconstruction.images.values() if i.name == "east_07.png")
    np.testing.assert_allclose(east_07.projection_center() - centre, [0, 7.0, 0], atol=0.01)


def test_street_box_pairs_on_a_designed_drive(prepared):
    output, _ = prepared
    pairs = {frozenset(pair) for pair in parse_pairs(output / "pairs-train.txt")}
    assert pairs == EXPECTED_PAIRS


def test_driving_direction_from_neighbouring_locations():
    positions = np.array([[0, 0, 0], [0, 0, 0], [0, 10, 0], [10, 10, 0], [10, 10, 0.5]], float)
    locations = sf.location_ids(positions)
    assert locations[0] == locations[1] and locations[3] == locations[4]  # one panorama, two images
    directions = sf.driving_directions(positions, ["a"] * 5, locations)
    s = np.sqrt(0.5)
    np.testing.assert_allclose(directions, [[0, 1, 0], [0, 1, 0], [s, s, 0], [1, 0, 0], [1, 0, 0]], atol=1e-12)


def test_street_box_exits():
    K = np.array([[100.0, 0, 0], [0, 100.0, 0], [0, 0, 1]])
    R = np.array([[[0.0, -1, 0], [0, 0, -1], [1, 0, 0]]])  # world-to-camera of a camera looking east
    t = np.zeros((1, 3))
    # optical axis (east, across the street); ~90 deg left (north, along it); ~straight down; up and north
    grid = np.array([[0.0, 0.0], [-1e9, 0.0], [0.0, 1e9], [-1e9, -1e9]])
    points, valid = sf.street_box_points(K[None], R, t, np.array([[0.0, 1.0, 0.0]]), grid)
    assert valid.tolist() == [[True, False, True, False]]
    np.testing.assert_allclose(points[0, 0], [10.0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(points[0, 2], [0.0, 0, -2.0], atol=1e-6)


def test_bad_inputs_name_the_file(tmp_path):
    image_dir, poses = write_fixture(tmp_path / "columns", header="name,track,latitude,longitude")
    with pytest.raises(ValueError, match=r"poses\.csv: missing columns"):
        sf.main(image_dir, poses, tmp_path / "out")
    image_dir, poses = write_fixture(tmp_path / "image")
    (image_dir / "east_07.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"db/east_07\.png"):
        sf.main(image_dir, poses, tmp_path / "out")
    image_dir, poses = write_fixture(tmp_path / "track", rows=ROWS[:2])
    with pytest.raises(ValueError, match="track 'drive0' has a single location"):
        sf.main(image_dir, poses, tmp_path / "out")
    image_dir, poses = write_fixture(tmp_path / "name", rows=[("east 00.png", *ROWS[0][1:]), *ROWS[1:]])
    with pytest.raises(ValueError, match=r"poses\.csv:2: image name 'east 00\.png' is empty or has whitespace"):
        sf.main(image_dir, poses, tmp_path / "out")
