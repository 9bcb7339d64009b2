
import cv2
import numpy as np
import pycolmap
import pytest

from scenes_hloc.data import euroc
from scenes_hloc.data.prepare import centre_crop_box
from scenes_hloc.data.pseudo_overlap import overlap_scores, pixel_grid
from scenes_hloc.io.colmap import posed_images, read_model
from scenes_hloc.io.pairs import parse_pairs

# cam0 calibration of the real dataset (every sequence shares it).
T_BS = np.array([[0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
                 [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
                 [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
                 [0.0, 0.0, 0.0, 1.0]])
FU, FV, CU, CV = 458.654, 457.296, 367.215, 248.375
DISTORTION = np.array([-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05])
K_CALIBRATED = np.array([[FU, 0, CU], [0, FV, CV], [0, 0, 1]])
K_PREPARED = np.array([[FU, 0, CU - 56], [0, FV, CV], [0, 0, 1]])
BLOB_UNDISTORTED = np.array([600.0, 100.0])  # a pixel of the undistorted 752x480 frame, far off-centre
BASE_NS = 1_403_636_579_000_000_000
# Nadir camera looking down: x_c = world x, y_c = -world y, z_c = -world z.
R_WC_NADIR = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])

SENSOR_YAML = """%YAML:1.0
# General sensor definitions.
sensor_type: camera
comment: VI-Sensor cam0 (MT9M034)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [{T_BS}]

# Camera specific definitions.
rate_hz: 20
resolution: [752, 480]
camera_model: pinhole
intrinsics: [{FU}, {FV}, {CU}, {CV}] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [{D}]
"""


def rotation_about(axis, angle):
    return cv2.Rodrigues(np.asarray(axis, float) / np.linalg.norm(axis) * angle)[0]


def blob_frame():
    """A dark 752x480 frame with a Gaussian blob where the distortion sends BLOB_UNDISTORTED."""
    normalized = (BLOB_UNDISTORTED - [CU, CV]) / [FU, FV]
    distorted = cv2.projectPoints(np.array([[*normalized, 1.0]]), np.zeros(3), np.zeros(3), K_CALIBRATED,
                                  DISTORTION)[0].ravel()
    ys, xs = np.mgrid[0:480, 0:752]
    blob = np.exp(-((xs - distorted[0]) ** 2 + (ys - distorted[1]) ** 2) / (2 * 1.5 ** 2))
    return np.round(10 + 230 * blob).astype(np.uint8)


def write_sequence(root, name, image_times_s, body_pose, gt_span_s, gt_rows=None):
    """An ASL-layout sequence: frames at image_times_s, 200 Hz ground truth over gt_span_s.

    body_pose(t) -> (R_WB, p_WB); ground-truth samples sit 1.3 ms off the 5 ms grid so that
    frames fall between samples.
    """
    cam = root / name / "mav0" / "cam0"
    (cam / "data").mkdir(parents=True)
    gt_dir = root / name / "mav0" / "state_groundtruth_estimate0"
    gt_dir.mkdir(parents=True)
    frame = blob_frame()
    image_ns = [BASE_NS + int(round(t * 1e9)) for t in image_times_s]
    lines = ["#timestamp [ns],filename"]
    for stamp in image_ns:
        cv2.imwrite(str(cam / "data" / f"{stamp}.png"), frame)
        lines.append(f"{stamp},{stamp}.png")
    (cam / "data.csv").write_text("\n".join(lines) + "\n")
    (cam / "sensor.yaml").write_text(SENSOR_YAML.format(
        T_BS=", ".join(repr(float(v)) for v in T_BS.ravel()), FU=FU, FV=FV, CU=CU, CV=CV,
        D=", ".join(repr(float(v)) for v in DISTORTION)))
    rows = ["#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
            "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1]"]
    for t in (np.arange(gt_span_s[0], gt_span_s[1], 0.005) + 0.0013 if gt_rows is None else gt_rows):
        R_WB, p_WB = body_pose(t)
        x, y, z, w = pycolmap.Rotation3d(R_WB).quat
        rows.append(",".join([str(BASE_NS + int(round(t * 1e9)))] + [repr(float(v)) for v in (*p_WB, w, x, y, z)]
                             + ["0.0"] * 3))
    (gt_dir / "data.csv").write_text("\n".join(rows) + "\n")
    return image_ns


def body_from_camera(R_WC, c_WC):
    """The body pose that puts cam0 at (R_WC, c_WC): T_WB = T_WC T_BS^-1."""
    R_WB = R_WC @ T_BS[:3, :3].T
    return R_WB, c_WC - R_WB @ T_BS[:3, 3]


# Nadir cameras 1 m above the floor of a Vicon room, moving along x at 1 m/s: frames at x = 0, 0.07,
# 0.5, 1.0 m. The 640-px-wide crop sees a 640 / FU = 1.395 m wide strip of floor, so the
# pseudo-overlap of two frames dx apart is 1 - dx / 1.395: (0,1) 0.95, (0,2) 0.64, (0,3) 0.28,
# (1,2) 0.69, (1,3) 0.33, (2,3) 0.64 -> within [0.4, 0.8]: (0,2), (1,2), (2,3).
NADIR_X = [0.0, 0.07, 0.5, 1.0]
NADIR_EXPECTED = {(0, 2), (1, 2), (2, 3)}


def nadir_body(t):
    return body_from_camera(R_WC_NADIR, np.array([t, 0.0, 1.0]))


# A camera tilted down and yawing at 0.8 rad/s about the vertical while moving: slerp and linear
# interpolation of the body pose are exact for this motion, so the composed poses must match.
R_WC_TILTED = rotation_about([0, 0, 1], 0.3) @ np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]]) @ rotation_about(
    [1, 0, 0], -0.4)


def yawing_camera(t):
    return rotation_about([0, 0, 1], 0.8 * t) @ R_WC_TILTED, np.array([0.5 * t, -0.2 * t, 1.2])


def yawing_body(t):
    return body_from_camera(*yawing_camera(t))


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    root = tmp_path_factory.mktemp("euroc")
    train_ns = write_sequence(root, "V1_01_easy", NADIR_X, nadir_body, (-0.1, 1.1))
    # The first frame precedes the ground truth (as in the real sequences): it must be left out.
    test_times = [-0.5, 0.1, 0.35, 0.6]
    test_ns = write_sequence(root, "V1_03_difficult", test_times, yawing_body, (0.0, 1.0))
    output = euroc.main(root, root / "prepared", test_sequences=["V1_03_difficult"], grid_step=8)
    return output, train_ns, test_ns, test_times


def test_sensor_yaml_with_opencv_header_parses(prepared):
    output, *_ = prepared
    calibration = euroc.read_sensor_yaml(output.parent / "V1_01_easy" / "mav0" / "cam0" / "sensor.yaml")
    np.testing.assert_allclose(calibration["T_BS"], T_BS)
    np.testing.assert_allclose(calibration["K"], K_CALIBRATED)
    np.testing.assert_allclose(calibration["distortion"], DISTORTION)
    assert calibration["size"] == (752, 480)


def test_crop_is_the_official_one():
    assert centre_crop_box(752, 480, 640, 480) == (56, 0, 640, 480)


def test_undistortion_maps_distorted_point_to_its_pinhole_projection(prepared):
    output, train_ns, *_ = prepared
    image = cv2.imread(str(output / "images" / "V1_01_easy" / f"{train_ns[0]}.png"), cv2.IMREAD_UNCHANGED)
    assert image.shape == (480, 640)
    expected = BLOB_UNDISTORTED - [56, 0]
    x0, y0 = np.round(expected).astype(int)
    window = image[y0 - 6:y0 + 7, x0 - 6:x0 + 7].astype(float) - 10
    ys, xs = np.mgrid[y0 - 6:y0 + 7, x0 - 6:x0 + 7]
    centroid = np.array([(window * xs).sum(), (window * ys).sum()]) / window.sum()
    np.testing.assert_allclose(centroid, expected, atol=0.2)


def test_model_poses_project_points_like_the_designed_cameras(prepared):
    output, train_ns, test_ns, test_times = prepared
    reconstruction = read_model(output / "sparse")
    images = posed_images(reconstruction)
    designed = {f"V1_01_easy/{stamp}.png": (R_WC_NADIR, np.array([x, 0.0, 1.0])) for stamp, x in zip(train_ns, NADIR_X)}
    designed.update({f"V1_03_difficult/{stamp}.png": yawing_camera(t) for stamp, t in zip(test_ns, test_times)})
    del designed[f"V1_03_difficult/{test_ns[0]}.png"]  # before the ground truth
    assert set(images) == set(designed)
    by_name = {image.name: image for image in reconstruction.images.values()}
    for name, (R_WC, centre) in designed.items():
        info = images[name]
        np.testing.assert_allclose(info["K"], K_PREPARED, atol=1e-9)
        assert info["size"] == (640, 480)
        point = centre + R_WC @ np.array([0.3, -0.2, 2.0])  # 2 m in front of the camera
        expected = K_PREPARED @ (R_WC.T @ (point - centre))
        expected = expected[:2] / expected[2]
        image = by_name[name]
        projected = reconstruction.cameras[image.camera_id].img_from_cam(image.cam_from_world() * point) - 0.5
        np.testing.assert_allclose(projected.ravel(), expected, atol=1e-6)


def test_hemisphere_pairs_on_a_designed_trajectory(prepared):
    output, train_ns, test_ns, _ = prepared
    index = {f"V1_01_easy/{stamp}.png": i for i, stamp in enumerate(train_ns)}
    train = {tuple(sorted((index[a], index[b]))) for a, b in parse_pairs(output / "pairs-train.txt")}
    assert train == NADIR_EXPECTED
    test_names = {f"V1_03_difficult/{stamp}.png" for stamp in test_ns[1:]}
    assert all(a in test_names and b in test_names for a, b in parse_pairs(output / "pairs-test.txt"))
    config = (output / "config.yaml").read_text()
    assert "test_sequences:\n- V1_03_difficult" in config and "pose_source: ground_truth" in config


def test_pseudo_overlap_follows_the_floor_strip_formula():
    sizes = np.array([[640, 480]] * 2)
    K = np.repeat(K_PREPARED[None], 2, 0)
    for dx in (0.2, 0.6, 1.0):
        R = np.repeat(R_WC_NADIR.T[None], 2, 0)
        t = -np.einsum("nij,nj->ni", R, [[0, 0, 1.0], [dx, 0, 1.0]])
        grid = pixel_grid(640, 480, 8)

        def surface(indices):
            points, valid = euroc.hemisphere_points(K[indices], R[indices], t[indices], grid, 0.0, 3.0)
            return points, valid, valid

        score = overlap_scores(np.array([[0, 1]]), surface, K, R, t, sizes)[0]
        assert abs(score - (1 - dx * FU / 640)) < 0.02


def test_hemisphere_rays_stop_at_plane_or_dome():
    K = np.array([[100.0, 0, 0], [0, 100.0, 0], [0, 0, 1]])
    centre = np.array([5.0, -3.0, 1.0])  # 3 m above the plane z = -2, dome radius 10
    grid = np.array([[0.0, 0.0], [1e8, 0.0], [0, 1e8]])  # optical axis; ~90 deg right; ~90 deg down
    R_WC = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # looking along +y, camera x = world x, y down
    R = R_WC.T[None]
    points, valid = euroc.hemisphere_points(K[None], R, -(R[0] @ centre)[None], grid, -2.0, 10.0)
    assert valid.all()
    horizontal = np.sqrt(10.0 ** 2 - 3.0 ** 2)  # a horizontal ray meets the dome at this distance
    np.testing.assert_allclose(points[0, 0], centre + [0, horizontal, 0], atol=1e-9)
    np.testing.assert_allclose(points[0, 1], centre + [horizontal, 0, 0], atol=1e-4)
    np.testing.assert_allclose(points[0, 2], [5.0, -3.0, -2.0], atol=1e-4)  # straight down: the plane


def test_interpolation_is_linear_and_slerp_and_drops_uncovered_frames():
    gt_times = np.array([0, 10, 20, 100], dtype=np.int64)
    positions = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 2, 0], [3.0, 0, 0]])
    angles = np.array([0.0, 0.2, 0.6, 0.7])
    quaternions = np.stack([np.cos(angles / 2), 0 * angles, 0 * angles, np.sin(angles / 2)], -1)  # about z
    R, p, has_pose = euroc.interpolate_poses(gt_times, positions, quaternions, np.array([-1, 0, 5, 15, 20, 50, 101]),
                                             max_gap_ns=20)
    assert has_pose.tolist() == [False, True, True, True, True, False, False]
    np.testing.assert_allclose(p[1:5], [[0, 0, 0], [0.5, 0, 0], [1.5, 1, 0], [2, 2, 0]])
    for matrix, angle in zip(R[1:5], [0.0, 0.1, 0.4, 0.6]):
        np.testing.assert_allclose(matrix, rotation_about([0, 0, 1], angle), atol=1e-12)


def test_missing_image_list_names_the_file(tmp_path):
    write_sequence(tmp_path, "MH_01_easy", [0.0, 0.1], nadir_body, (-0.1, 0.2))
    (tmp_path / "MH_01_easy" / "mav0" / "cam0" / "data.csv").unlink()
    with pytest.raises(FileNotFoundError, match=r"MH_01_easy/mav0/cam0/data\.csv"):
        euroc.main(tmp_path, tmp_path / "out", test_sequences=[])


def test_frames_without_ground_truth_name_the_file(tmp_path):
    write_sequence(tmp_path, "MH_01_easy", [0.0, 0.1], nadir_body, (5.0, 6.0))
    with pytest.raises(ValueError, match=r"state_groundtruth_estimate0/data\.csv"):
        euroc.main(tmp_path, tmp_path / "out", test_sequences=[])


def test_missing_test_sequence_is_an_error(tmp_path):
    write_sequence(tmp_path, "MH_01_easy", [0.0, 0.1], nadir_body, (-0.1, 0.2))
    with pytest.raises(FileNotFoundError, match="MH_05_difficult"):
        euroc.main(tmp_path, tmp_path / "out")


def test_partial_ground_truth_warns(tmp_path, package_log):
    write_sequence(tmp_path, "V2_01_easy", [0.0, 0.3, 0.6], nadir_body, (0.2, 1.0))
    timestamps, *_ = euroc.sequence_poses(tmp_path / "V2_01_easy", frame_step=1, max_gap_s=0.05)
    assert len(timestamps) == 2 and "1 of 3 frames" in package_log.text
