"""Triangulation, reconstruction and localisation with pycolmap on a rendered collection (SIFT via match_dense)."""
import copy

import numpy as np
import pycolmap
import pytest

from scenes_hloc import localize_sfm, match_dense, reconstruction, triangulation
from scenes_hloc.io.colmap import posed_images, read_model, write_posed_model
from scenes_hloc.io.pairs import write_pairs


def view_distance(a, b):
    """Camera-centre distance (m) + viewing-direction angle (rad): small for views of the same surfaces."""
    centre = lambda pose: -pose["R"].T @ pose["t"]  # noqa: E731
    return np.linalg.norm(centre(a) - centre(b)) + np.arccos(np.clip(a["R"][2] @ b["R"][2], -1, 1))


@pytest.fixture(scope="module")
def matched(indoor_320, tmp_path_factory):
    """6 db images (exhaustive pairs) matched with sift_aachen, their posed model, 3 queries matched to them."""
    work = tmp_path_factory.mktemp("sfm")
    images = indoor_320 / "images"
    gt = posed_images(read_model(indoor_320 / "sparse"))
    names = sorted(gt)
    db = names[:6]
    queries = sorted(names[12:], key=lambda n: min(view_distance(gt[n], gt[d]) for d in db))[:2]
    write_posed_model(work / "reference", db, [gt[n]["K"] for n in db], [gt[n]["R"] for n in db],
                      [gt[n]["t"] for n in db], [gt[n]["size"] for n in db])
    pairs = write_pairs(work / "pairs-db.txt", [(a, b) for i, a in enumerate(db) for b in db[i + 1:]])
    conf = copy.deepcopy(match_dense.confs["sift_aachen"])
    features, matches = match_dense.main(conf, pairs, images, export_dir=work, num_workers=0)
    loc_pairs = write_pairs(work / "pairs-loc.txt", [(q, d) for q in queries for d in db])
    match_dense.main(conf, loc_pairs, images, features=features, matches=matches, max_kps=None, num_workers=0)
    return {"work": work, "images": images, "gt": gt, "db": db, "queries": queries, "pairs": pairs,
            "loc_pairs": loc_pairs, "features": features, "matches": matches}


def test_triangulation_writes_configured_geometries(matched):
    m = matched
    model = triangulation.main(m["work"] / "tri", m["work"] / "reference", m["images"], m["pairs"], m["features"],
                               m["matches"])
    assert model.num_reg_images() == 6 and model.num_points3D() > 100
    with pycolmap.Database.open(m["work"] / "tri" / "database.db") as db:
        _, geometries = db.read_two_view_geometries()
    assert geometries and all(g.config == pycolmap.TwoViewGeometryConfiguration.CALIBRATED for g in geometries)
    # the pose-based check keeps most SIFT matches of a rendered scene and drops some (4 px from a line)
    raw = sum(len(triangulation.read_matches(m["matches"], a, b)[0]) for a, b in triangulation.parse_pairs(m["pairs"]))
    kept = sum(len(g.inlier_matches) for g in geometries)
    assert 0.5 * raw < kept < raw
    for kwargs in ({"estimate_two_view_geometries": True}, {"skip_geometric_verification": True}):
        other = triangulation.main(m["work"] / "tri_other", m["work"] / "reference", m["images"], m["pairs"],
                                   m["features"], m["matches"], **kwargs)
        assert other.num_points3D() > 100, kwargs


def test_reconstruction_registers_all_images(matched):
    m = matched
    K = m["gt"][m["db"][0]]["K"]
    params = ",".join(map(str, [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]))
    model = reconstruction.main(m["work"] / "rec", m["images"], m["pairs"], m["features"], m["matches"],
                                camera_mode=pycolmap.CameraMode.SINGLE, image_list=m["db"],
                                image_options={"camera_model": "PINHOLE", "camera_params": params},
                                mapper_options={"min_model_size": 3})
    assert model is not None and model.num_reg_images() == 6
    assert (m["work"] / "rec" / "images.bin").exists()
    # seeded and on one thread, the same matches give the same model (COLMAP's default seed is drawn anew per run;
    # several threads still let the bundle adjustment's timing change it)
    once, again = (reconstruction.main(m["work"] / f"rec_{run}", m["images"], m["pairs"], m["features"], m["matches"],
                                       camera_mode=pycolmap.CameraMode.SINGLE, image_list=m["db"],
                                       image_options={"camera_model": "PINHOLE", "camera_params": params},
                                       mapper_options={"min_model_size": 3, "num_threads": 1}) for run in (0, 1))
    poses = [{image.name: image.cam_from_world().matrix() for image in rec.images.values()} for rec in (once, again)]
    assert poses[0].keys() == poses[1].keys() and all(np.array_equal(poses[0][n], poses[1][n]) for n in poses[0])


def test_localisation_results_file(matched):
    m = matched
    model = triangulation.main(m["work"] / "tri_loc", m["work"] / "reference", m["images"], m["pairs"],
                               m["features"], m["matches"])
    lines = []
    for name in m["queries"]:
        K, (w, h) = m["gt"][name]["K"], m["gt"][name]["size"]
        lines.append(f"{name} PINHOLE {w} {h} {K[0, 0]} {K[1, 1]} {K[0, 2] + 0.5} {K[1, 2] + 0.5}\n")
    (m["work"] / "queries_with_intrinsics.txt").write_text("".join(lines))
    results = m["work"] / "results.txt"
    localize_sfm.main(model, m["work"] / "queries_*.txt", m["loc_pairs"], m["features"], m["matches"], results)
    poses = localize_sfm.read_results(results)
    assert list(poses) == m["queries"]
    errors = []
    for name, (qvec, tvec) in poses.items():
        R = pycolmap.Rotation3d(np.r_[qvec[1:], qvec[0]]).matrix()
        gt = m["gt"][name]
        errors.append(np.linalg.norm(-R.T @ tvec + gt["R"].T @ gt["t"]))
    assert np.median(errors) < 0.2, errors  # metres, in an 8 m room at 320x240
    inliers = (m["work"] / "results.txt_inliers.txt").read_text().split("\n")[0].split()
    assert inliers[0] == m["queries"][0] and int(inliers[1]) > 15
    assert (m["work"] / "results.txt_logs.pkl").exists()
    # seeded: the same matches localise the queries to the same poses
    localize_sfm.main(model, m["work"] / "queries_*.txt", m["loc_pairs"], m["features"], m["matches"],
                      m["work"] / "results_again.txt")
    assert (m["work"] / "results_again.txt").read_text() == results.read_text()
