"""Image pairs of a collection as network inputs, with their supervision.

Each item (a dict, batched by the default collate):

- ``image0``, ``image1``: [1, H, W] float in [0, 1] (grayscale network input);
- ``mask0``, ``mask1``: [H, W] bool, False on padding;
- ``F``: [3, 3] with x1ᵀ F x0 = 0 in input pixels (from the relative pose, or bootstrapped), unit norm;
- ``F_directions``: [7, 3, 3] a bootstrapped F's first-order uncertainty from its RANSAC inliers
  (``geometry.fundamental_uncertainty``, in the scale of ``F``; zeros for pose / depth supervision and for
  pairs stored without inliers); ``bootstrapped``: bool;
- ``K0``, ``K1`` [3, 3] and ``T_0to1`` [4, 4] (identity when the collection has no poses; for bootstrap
  supervision K0, K1 are the COLMAP model's intrinsics when one is given, T stays identity);
- ``R_supervision`` [3, 3], ``t_supervision`` [3]: the relative pose behind F (noisy under ``pose_noise_deg``;
  for bootstrap supervision with a model, recovered from E = K1ᵀ F K0 and the inliers, t unit; else I, 0);
- ``depth0``, ``depth1``: [H, W] camera z-depth at input resolution (zeros without ``depth`` supervision);
- ``matches0``, ``matches1``: [MAX_MATCHES, 2] a teacher's matches (the RANSAC inliers stored with a
  bootstrapped F) in input pixels with ``matches_valid`` [MAX_MATCHES] bool (``bootstrap`` and ``distill``
  pairs stored with inliers; none valid otherwise): the loss of ``distill`` pairs (``has_matches``), where
  ``bootstrap`` pairs' training windows are cut (``data.crops``);
- ``epipolar``: bool, supervised by F (``pose`` / ``bootstrap``); ``has_depth``: bool (``depth``);
  ``has_matches``: bool (``distill``);
- ``scale0``, ``scale1``: [2] original / input pixel size; ``names``: (name0, name1).

Every item carries every key, so datasets of different supervision mix within one batch.

Supervision modes: ``pose`` (F from the collection's COLMAP model), ``bootstrap`` (F from a
supervision h5 of ``training.bootstrap``), ``depth`` (correspondences from depth + pose: the
original losses), ``distill`` (the correspondences are the RANSAC inliers stored in such a supervision h5, a
teacher's matches: the original losses on them, i.e. distillation of the teacher). Input size: ``image_size``
[W, H] resizes every image to exactly that size; ``resize_max`` N scales the long side to N and pads
bottom/right to N x N (San Francisco).
"""
import math
from pathlib import Path

import cv2
import numpy as np
import torch

from ..geometry import fundamental_from_pose, fundamental_uncertainty
from ..io.colmap import posed_images, read_model
from ..io.pairs import parse_pairs
from ..matching import read_image
from .depth import depth_path, read_depth, relative_transform

SUPERVISIONS = ("pose", "bootstrap", "depth", "distill")
MAX_MATCHES = 1024  # a teacher's matches per item (fixed, so that items batch); more are subsampled


def resize_transform(scale):
    """S [3, 3] mapping input pixels to original pixels (hloc's pixel-centre rule) for scale (sx, sy)."""
    sx, sy = scale
    return np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])


def fundamental_to_input(F, scale0, scale1):
    """F between original images -> F between resized inputs (F_in = S1ᵀ F S0)."""
    return resize_transform(scale1).T @ F @ resize_transform(scale0)


def intrinsics_to_input(K, scale):
    return np.linalg.inv(resize_transform(scale)) @ K


def perturb_pose(R, t, degrees, rng):
    """(R, t) with noise of exactly ``degrees`` in both (the paper's pose-noise ablation): R composed with a
    rotation about a random axis, and the direction of t turned about a random axis perpendicular to it
    (its length kept: the epipolar geometry sees only the direction)."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R_noisy = cv2.Rodrigues(axis * math.radians(degrees))[0] @ R
    norm = np.linalg.norm(t)
    if norm == 0:
        return R_noisy, t
    perpendicular = np.cross(t / norm, rng.normal(size=3))
    perpendicular /= np.linalg.norm(perpendicular)
    return R_noisy, cv2.Rodrigues(perpendicular * math.radians(degrees))[0] @ t


def recover_pose(F, K0, K1, kpts0, kpts1):
    """The relative pose (R [3, 3], t [3] unit) behind F between cameras K0, K1 [3, 3]: E = K1ᵀ F K0 decomposed,
    the one of its four (R, ±t) that puts most of the matches kpts0, kpts1 [M, 2] (pixels) in front of both
    cameras (cheirality, OpenCV's recoverPose)."""
    normalized = [(np.asarray(k, np.float64) - K[[0, 1], [2, 2]]) / K[[0, 1], [0, 1]]
                  for k, K in ((kpts0, K0), (kpts1, K1))]
    _, R, t, _ = cv2.recoverPose(K1.T @ F @ K0, *normalized, np.eye(3))
    return R, t[:, 0]


class PairDataset(torch.utils.data.Dataset):
    def __init__(self, image_dir, pairs, supervision="pose", model=None, bootstrap=None, depth_root=None,
                 image_size=None, resize_max=None, pose_noise_deg=0.0, seed=0, grayscale=True):
        if supervision not in SUPERVISIONS:
            raise ValueError(f"Unknown supervision '{supervision}'; expected one of {SUPERVISIONS}.")
        if (image_size is None) == (resize_max is None):
            raise ValueError("Give exactly one of image_size [W, H] and resize_max.")
        self.image_dir = Path(image_dir)
        self.pairs = parse_pairs(pairs) if isinstance(pairs, (str, Path)) else list(pairs)
        self.supervision = supervision
        self.image_size, self.resize_max = image_size, resize_max
        self.pose_noise_deg, self.seed = pose_noise_deg, seed
        self.grayscale = grayscale  # False: RGB images [3, H, W] (the sparse matchers' detectors)
        self.depth_root = Path(depth_root) if depth_root is not None else None
        self.images = None
        self.pairs_without_inliers = []  # bootstrapped pairs whose F has no uncertainty (stored without inliers)
        if supervision in ("pose", "depth") or (supervision == "bootstrap" and model is not None):
            if model is None:
                raise ValueError(f"Supervision '{supervision}' needs the collection's COLMAP model.")
            self.images = posed_images(read_model(model), model)
            missing = sorted({n for p in self.pairs for n in p if n not in self.images})
            if missing:
                raise KeyError(f"Pairs name images absent from the COLMAP model {model}: {missing[:5]}")
        if supervision == "depth" and self.depth_root is None:
            raise ValueError("Supervision 'depth' needs depth_root (the folder holding depth/).")
        if supervision in ("bootstrap", "distill"):
            self._read_bootstrap(bootstrap, model)
        if supervision == "distill" and self.pairs_without_inliers:
            raise ValueError(f"Supervision 'distill' learns the teacher's matches, the inliers stored with each pair, "
                             f"and {bootstrap} stores none (or at most 7) for {len(self.pairs_without_inliers)} pairs, "
                             f"e.g. {self.pairs_without_inliers[0]}; rerun the bootstrap into a new file.")

    def _read_bootstrap(self, bootstrap, model):
        """F of each accepted pair as (name0, name1) (pairs the bootstrap rejected carry no supervision), the
        uncertainty of each one stored with its inliers, and with a model the pose recovered from it."""
        from ..io.supervision import read_inliers, read_supervision
        if bootstrap is None:
            raise ValueError(f"Supervision '{self.supervision}' needs the supervision h5 of `scenes-hloc bootstrap`.")
        fundamentals, inliers = read_supervision(bootstrap), read_inliers(bootstrap)
        self.fundamentals, self.uncertainties, self.recovered_poses, self.matches = {}, {}, {}, {}
        for pair in self.pairs:
            if pair in fundamentals:
                F, matches = fundamentals[pair], inliers.get(pair)
            elif pair[::-1] in fundamentals:
                F, matches = fundamentals[pair[::-1]].T, inliers.get(pair[::-1])
                if matches is not None:
                    matches = matches[::-1]
            else:
                continue
            self.fundamentals[pair] = F
            if matches is not None and len(matches[0]) > 7:
                self.matches[pair] = matches
                self.uncertainties[pair] = fundamental_uncertainty(F, *matches)
                if model is not None:
                    self.recovered_poses[pair] = recover_pose(F, self.images[pair[0]]["K"], self.images[pair[1]]["K"],
                                                              *matches)
        self.pairs = [p for p in self.pairs if p in self.fundamentals]
        if not self.pairs:
            raise ValueError(f"No pair of the list has accepted bootstrap supervision in {bootstrap}.")
        self.pairs_without_inliers = [p for p in self.pairs if p not in self.uncertainties]

    def __len__(self):
        return len(self.pairs)

    def _input_size(self, width, height):
        if self.image_size is not None:
            return tuple(self.image_size)
        factor = self.resize_max / max(width, height)
        return max(int(round(width * factor)), 1), max(int(round(height * factor)), 1)

    def _load(self, name):
        """(image [C, H, W] float in [0, 1] on its canvas, valid mask [H, W], scale (x, y), resized (w, h))."""
        image = read_image(self.image_dir / name, grayscale=self.grayscale)
        height, width = image.shape[:2]
        new_w, new_h = self._input_size(width, height)
        interpolation = cv2.INTER_AREA if new_w < width else cv2.INTER_LINEAR
        resized = cv2.resize(image, (new_w, new_h), interpolation=interpolation).reshape(new_h, new_w, -1)
        canvas_w, canvas_h = (new_w, new_h) if self.image_size is not None else (self.resize_max,) * 2
        canvas = np.zeros((resized.shape[2], canvas_h, canvas_w), np.float32)
        canvas[:, :new_h, :new_w] = resized.transpose(2, 0, 1) / 255.0
        mask = np.zeros((canvas_h, canvas_w), bool)
        mask[:new_h, :new_w] = True
        return canvas, mask, np.array([width / new_w, height / new_h]), (new_w, new_h)

    def _depth(self, name, new_size, canvas_shape):
        depth = cv2.resize(read_depth(depth_path(self.depth_root, name)), new_size, interpolation=cv2.INTER_NEAREST)
        canvas = np.zeros(canvas_shape, np.float32)
        canvas[:depth.shape[0], :depth.shape[1]] = depth
        return canvas

    def _teacher_matches(self, index, scale0, scale1):
        """The pair's stored matches [2, M, 2] in input pixels (hloc's pixel-centre rule), at most MAX_MATCHES:
        a subset drawn per (seed, index) beyond that."""
        matches = self.matches[self.pairs[index]]
        if len(matches[0]) > MAX_MATCHES:
            keep = np.sort(np.random.default_rng((self.seed, index)).choice(len(matches[0]), MAX_MATCHES, False))
            matches = (matches[0][keep], matches[1][keep])
        return np.stack([(np.asarray(points, np.float64) + 0.5) / scale - 0.5
                         for points, scale in zip(matches, (scale0, scale1))]).astype(np.float32)

    def __getitem__(self, index):
        name0, name1 = self.pairs[index]
        image0, mask0, scale0, size0 = self._load(name0)
        image1, mask1, scale1, size1 = self._load(name1)
        item = {"image0": torch.from_numpy(image0), "image1": torch.from_numpy(image1),
                "mask0": torch.from_numpy(mask0), "mask1": torch.from_numpy(mask1),
                "scale0": torch.from_numpy(scale0), "scale1": torch.from_numpy(scale1), "names": (name0, name1)}
        K0 = K1 = np.eye(3)
        T = np.eye(4)
        R_supervision, t_supervision = np.eye(3), np.zeros(3)  # the pose behind F (none when bootstrapped alone)
        F_directions = np.zeros((7, 3, 3))
        depth0, depth1 = np.zeros_like(image0[0]), np.zeros_like(image1[0])
        matches = np.zeros((2, MAX_MATCHES, 2), np.float32)
        matches_valid = np.zeros(MAX_MATCHES, bool)
        if self.supervision in ("bootstrap", "distill"):
            F = fundamental_to_input(self.fundamentals[(name0, name1)], scale0, scale1)
            if (name0, name1) in self.uncertainties:
                F_directions = np.stack([fundamental_to_input(D, scale0, scale1)
                                         for D in self.uncertainties[(name0, name1)]])
            if (name0, name1) in self.recovered_poses:
                K0 = intrinsics_to_input(self.images[name0]["K"], scale0)
                K1 = intrinsics_to_input(self.images[name1]["K"], scale1)
                R_supervision, t_supervision = self.recovered_poses[(name0, name1)]
            if (name0, name1) in self.matches:
                teacher = self._teacher_matches(index, scale0, scale1)
                matches[:, :teacher.shape[1]], matches_valid[:teacher.shape[1]] = teacher, True
        else:
            info0, info1 = self.images[name0], self.images[name1]
            K0, K1 = intrinsics_to_input(info0["K"], scale0), intrinsics_to_input(info1["K"], scale1)
            T = relative_transform(info0, info1)
            R_supervision, t_supervision = T[:3, :3], T[:3, 3]
            if self.pose_noise_deg:
                rng = np.random.default_rng((self.seed, index))
                R_supervision, t_supervision = perturb_pose(R_supervision, t_supervision, self.pose_noise_deg, rng)
            F = fundamental_from_pose(*(torch.from_numpy(x) for x in (K0, K1, R_supervision, t_supervision))).numpy()
            if self.supervision == "depth":
                depth0 = self._depth(name0, size0, image0.shape[1:])
                depth1 = self._depth(name1, size1, image1.shape[1:])
        item.update({"K0": torch.from_numpy(K0), "K1": torch.from_numpy(K1), "T_0to1": torch.from_numpy(T),
                     "depth0": torch.from_numpy(depth0), "depth1": torch.from_numpy(depth1),
                     "F": torch.from_numpy(F / np.linalg.norm(F)),
                     "F_directions": torch.from_numpy(F_directions / np.linalg.norm(F)),
                     "bootstrapped": self.supervision == "bootstrap",
                     "R_supervision": torch.from_numpy(R_supervision), "t_supervision": torch.from_numpy(t_supervision),
                     "matches0": torch.from_numpy(matches[0]), "matches1": torch.from_numpy(matches[1]),
                     "matches_valid": torch.from_numpy(matches_valid),
                     "epipolar": self.supervision in ("pose", "bootstrap"), "has_depth": self.supervision == "depth",
                     "has_matches": self.supervision == "distill"})
        return item
