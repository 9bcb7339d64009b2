"""Localise query images against a triangulated model (hloc's localize_sfm.main).

Results file (what visuallocalization.net takes): one line per localised query,
``<basename> qw qx qy qz tx ty tz`` with the world-to-camera pose. Beside it,
``<results>_logs.pkl`` (hloc's logs) and ``<results>_inliers.txt`` (name, PnP inliers,
2D-3D correspondences, matches).
"""
import argparse
import pickle
from collections import defaultdict
from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

from . import logger
from .config import deep_update
from .io import atomic_write
from .io.h5 import read_keypoints, read_matches
from .io.pairs import parse_retrieval
from .triangulation import COLMAP_SEED


def parse_image_list(path, with_intrinsics=False):
    """[(name, pycolmap.Camera)] (or [name]) from a list file: ``name [MODEL width height params...]``."""
    images = []
    for line_number, line in enumerate(Path(path).read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        name, *data = line.split()
        if not with_intrinsics:
            images.append(name)
            continue
        if len(data) < 4:
            raise ValueError(f"{path}:{line_number}: expected 'name MODEL width height params...', got {line!r}")
        model, width, height, *params = data
        camera = pycolmap.Camera(model=model, width=int(width), height=int(height),
                                 params=np.array(params, dtype=np.float64))
        images.append((name, camera))
    if not images:
        raise ValueError(f"No images in list file {path}.")
    return images


def parse_image_lists(paths, with_intrinsics=False):
    """Concatenated lists of every file matching ``paths`` (its name may be a glob)."""
    paths = Path(paths)
    files = sorted(paths.parent.glob(paths.name))
    if not files:
        raise FileNotFoundError(f"No list file matches {paths}.")
    return [item for file in files for item in parse_image_list(file, with_intrinsics)]


def do_covisibility_clustering(frame_ids, reconstruction):
    """Split db images into groups connected by shared 3D points, largest first."""
    clusters, visited = [], set()
    for frame_id in frame_ids:
        if frame_id in visited:
            continue
        cluster, queue = [], {frame_id}
        while queue:
            exploration_frame = queue.pop()
            if exploration_frame in visited:
                continue
            visited.add(exploration_frame)
            cluster.append(exploration_frame)
            observed = reconstruction.images[exploration_frame].points2D
            connected = {track.image_id for p2D in observed if p2D.has_point3D()
                         for track in reconstruction.points3D[p2D.point3D_id].track.elements}
            queue |= {i for i in connected if i in frame_ids and i not in visited}
        clusters.append(cluster)
    return sorted(clusters, key=len, reverse=True)


class QueryLocalizer:
    def __init__(self, reconstruction, config=None):
        self.reconstruction = reconstruction
        self.config = config or {}
        self.estimation = deep_update({"ransac": {"random_seed": COLMAP_SEED}}, self.config.get("estimation", {}))

    def localize(self, points2D_all, points2D_idxs, points3D_ids, query_camera):
        points2D = np.asarray(points2D_all[points2D_idxs], dtype=np.float64).reshape(-1, 2)
        points3D = np.array([self.reconstruction.points3D[j].xyz for j in points3D_ids], dtype=np.float64)
        if len(points2D) == 0:
            return None
        return pycolmap.estimate_and_refine_absolute_pose(
            points2D, points3D.reshape(-1, 3), query_camera,
            estimation_options=self.estimation, refinement_options=self.config.get("refinement", {}))


def pose_from_cluster(localizer, qname, query_camera, db_ids, features_path, matches_path):
    """PnP from the 2D-3D correspondences of the query's matches to ``db_ids``; (result or None, log)."""
    kpq = read_keypoints(features_path, qname).astype(np.float64) + 0.5  # COLMAP coordinates
    kp_idx_to_3D = defaultdict(list)
    kp_idx_to_3D_to_db = defaultdict(lambda: defaultdict(list))
    num_matches = 0
    for i, db_id in enumerate(db_ids):
        image = localizer.reconstruction.images[db_id]
        if image.num_points3D == 0:
            logger.debug("No 3D points found for %s.", image.name)
            continue
        points3D_ids = np.array([p.point3D_id if p.has_point3D() else -1 for p in image.points2D])
        matches, _ = read_matches(matches_path, qname, image.name)
        if len(matches) and matches[:, 1].max() >= len(points3D_ids):
            raise IndexError(f"{matches_path}: pair ({qname}, {image.name}) indexes keypoint {matches[:, 1].max()} "
                             f"but the model's image has {len(points3D_ids)} points2D: the features differ from "
                             "those the model was triangulated from.")
        matches = matches[points3D_ids[matches[:, 1]] != -1]
        num_matches += len(matches)
        for idx, m in matches:
            id_3D = points3D_ids[m]
            kp_idx_to_3D_to_db[idx][id_3D].append(i)
            if id_3D not in kp_idx_to_3D[idx]:  # one observation per (keypoint, 3D point)
                kp_idx_to_3D[idx].append(id_3D)
    idxs = list(kp_idx_to_3D.keys())
    mkp_idxs = [i for i in idxs for _ in kp_idx_to_3D[i]]
    mp3d_ids = [j for i in idxs for j in kp_idx_to_3D[i]]
    ret = localizer.localize(kpq, mkp_idxs, mp3d_ids, query_camera)
    if ret is not None:
        ret["camera"] = query_camera
    mkp_to_3D_to_db = [(j, kp_idx_to_3D_to_db[i][j]) for i in idxs for j in kp_idx_to_3D[i]]
    log = {"db": db_ids, "PnP_ret": ret, "keypoints_query": kpq[mkp_idxs], "points3D_ids": mp3d_ids,
           "points3D_xyz": None, "num_matches": num_matches, "keypoint_index_to_db": (mkp_idxs, mkp_to_3D_to_db)}
    return ret, log


def write_results(path, cam_from_world, prepend_camera_name=False):
    """``name qw qx qy qz tx ty tz`` per query (basename, optionally with its folder)."""
    lines = []
    for query, pose in cam_from_world.items():
        qvec = " ".join(map(str, pose.rotation.quat[[3, 0, 1, 2]]))
        tvec = " ".join(map(str, pose.translation))
        name = query.split("/")[-1]
        if prepend_camera_name:
            name = query.split("/")[-2] + "/" + name
        lines.append(f"{name} {qvec} {tvec}\n")
    with atomic_write(path) as tmp:
        tmp.write_text("".join(lines))


def read_results(path):
    """{name: (qvec wxyz [4], tvec [3])} from a results file."""
    poses = {}
    for line_number, line in enumerate(Path(path).read_text().splitlines(), 1):
        tokens = line.split()
        if len(tokens) != 8:
            raise ValueError(f"{path}:{line_number}: expected 'name qw qx qy qz tx ty tz', got {line!r}")
        poses[tokens[0]] = (np.array(tokens[1:5], dtype=np.float64), np.array(tokens[5:], dtype=np.float64))
    return poses


def main(reference_sfm, queries, retrieval, features, matches, results, ransac_thresh=12,
         covisibility_clustering=False, prepend_camera_name=False, config=None):
    """Localise every query of ``queries`` (list files with intrinsics, glob allowed) and write ``results``.

    Without clustering a query that fails gets the pose of its first retrieved db image (hloc).
    config: {"estimation": AbsolutePoseEstimationOptions, "refinement": AbsolutePoseRefinementOptions}.
    """
    for path in (Path(retrieval), Path(features), Path(matches)):
        if not path.exists():
            raise FileNotFoundError(f"Localisation input {path} does not exist.")
    queries = parse_image_lists(queries, with_intrinsics=True)
    retrieval_dict = parse_retrieval(retrieval)
    logger.info("Reading the 3D model...")
    if not isinstance(reference_sfm, pycolmap.Reconstruction):
        reference_sfm = pycolmap.Reconstruction(reference_sfm)
    db_name_to_id = {image.name: i for i, image in reference_sfm.images.items()}
    config = {"estimation": {"ransac": {"max_error": ransac_thresh}}, **(config or {})}
    localizer = QueryLocalizer(reference_sfm, config)

    cam_from_world, inliers = {}, []
    logs = {"features": features, "matches": matches, "retrieval": retrieval, "loc": {}}
    logger.info("Starting localization...")
    for qname, qcam in tqdm(queries, desc="localisation", unit="query"):
        if qname not in retrieval_dict:
            logger.warning("No images retrieved for query image %s. Skipping...", qname)
            continue
        db_ids = []
        for name in retrieval_dict[qname]:
            if name not in db_name_to_id:
                logger.warning("Image %s was retrieved but not in database", name)
                continue
            db_ids.append(db_name_to_id[name])
        if not db_ids:
            logger.warning("No retrieved image of query %s is in the model. Skipping...", qname)
            continue
        if covisibility_clustering:
            clusters = do_covisibility_clustering(db_ids, reference_sfm)
            best_inliers, best_cluster, logs_clusters = 0, None, []
            for i, cluster_ids in enumerate(clusters):
                ret, log = pose_from_cluster(localizer, qname, qcam, cluster_ids, features, matches)
                if ret is not None and ret["num_inliers"] > best_inliers:
                    best_cluster, best_inliers = i, ret["num_inliers"]
                logs_clusters.append(log)
            ret, log = None, {"num_matches": 0, "points3D_ids": []}  # a failed query gets no line
            if best_cluster is not None:
                log = logs_clusters[best_cluster]
                ret = log["PnP_ret"]
                cam_from_world[qname] = ret["cam_from_world"]
            logs["loc"][qname] = {"db": db_ids, "best_cluster": best_cluster, "log_clusters": logs_clusters,
                                  "covisibility_clustering": covisibility_clustering}
        else:
            ret, log = pose_from_cluster(localizer, qname, qcam, db_ids, features, matches)
            if ret is not None:
                cam_from_world[qname] = ret["cam_from_world"]
            else:
                cam_from_world[qname] = reference_sfm.images[db_ids[0]].cam_from_world()
            log["covisibility_clustering"] = covisibility_clustering
            logs["loc"][qname] = log
        inliers.append((qname, 0 if ret is None else int(ret["num_inliers"]), len(log["points3D_ids"]),
                        log["num_matches"]))

    logger.info("Localized %d / %d images.", len(cam_from_world), len(queries))
    if inliers:
        counts = np.array([n for _, n, _, _ in inliers])
        logger.info("PnP inliers per query: min/median/max %d/%d/%d, %d queries failed.",
                    counts.min(), np.median(counts), counts.max(), (counts == 0).sum())
    logger.info("Writing poses to %s...", results)
    write_results(results, cam_from_world, prepend_camera_name)
    with atomic_write(f"{results}_inliers.txt") as tmp:
        tmp.write_text("".join(f"{name} {n} {c} {m}\n" for name, n, c, m in inliers))
    with atomic_write(f"{results}_logs.pkl") as tmp, open(tmp, "wb") as f:
        pickle.dump(logs, f)
    logger.info("Done!")


def build_parser():
    parser = argparse.ArgumentParser(description="Localise queries against a triangulated COLMAP model.")
    parser.add_argument("--reference_sfm", type=Path, required=True)
    parser.add_argument("--queries", type=Path, required=True, help="queries with intrinsics (glob allowed)")
    parser.add_argument("--features", type=Path, required=True)
    parser.add_argument("--matches", type=Path, required=True)
    parser.add_argument("--retrieval", type=Path, required=True)
    parser.add_argument("--results", type=Path, required=True)
    parser.add_argument("--ransac_thresh", type=float, default=12.0)
    parser.add_argument("--covisibility_clustering", action="store_true")
    parser.add_argument("--prepend_camera_name", action="store_true")
    return parser


if __name__ == "__main__":
    args = build_parser().parse_args()
    main(args.reference_sfm, args.queries, args.retrieval, args.features, args.matches, args.results,
         args.ransac_thresh, args.covisibility_clustering, args.prepend_camera_name)
