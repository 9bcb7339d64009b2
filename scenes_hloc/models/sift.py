"""OpenCV SIFT + mutual nearest neighbour with Lowe's ratio test: a matcher that needs no weights."""
import cv2
import numpy as np
import torch
from torch import nn

default_conf = {"max_keypoints": 8192, "ratio_threshold": 0.8}


class Matcher(nn.Module):
    def __init__(self, conf):
        super().__init__()
        unknown = set(conf) - set(default_conf) - {"name"}
        if unknown:
            raise KeyError(f"Unknown sift matcher options {sorted(unknown)}; known: {sorted(default_conf)}.")
        self.conf = {**default_conf, **conf}
        self.sift = cv2.SIFT_create(nfeatures=self.conf["max_keypoints"])
        # no parameters, but the pipeline reads the device from one
        self.register_buffer("device_marker", torch.empty(0), persistent=False)

    def _detect(self, image):
        """image [1, C, H, W] in [0, 1] -> (keypoints [K, 2] hloc convention, descriptors [K, 128])."""
        gray = image[0].mean(0) if image.shape[1] > 1 else image[0, 0]
        gray = (gray.float().cpu().numpy() * 255).round().clip(0, 255).astype(np.uint8)
        keypoints, descriptors = self.sift.detectAndCompute(gray, None)
        if not keypoints:
            return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32)
        # OpenCV keypoints share hloc's convention (top-left pixel centre at 0, 0)
        return np.array([kp.pt for kp in keypoints], np.float32), descriptors.astype(np.float32)

    def forward(self, data):
        """{"image0": [1, C, H0, W0], "image1": [1, C, H1, W1]} -> keypoints0/1 [M, 2], scores [M]."""
        kpts0, desc0 = self._detect(data["image0"])
        kpts1, desc1 = self._detect(data["image1"])
        idx0, idx1, scores = mutual_ratio_matches(desc0, desc1, self.conf["ratio_threshold"])
        device = self.device_marker.device
        return {"keypoints0": torch.from_numpy(kpts0[idx0]).to(device),
                "keypoints1": torch.from_numpy(kpts1[idx1]).to(device),
                "scores": torch.from_numpy(scores).to(device)}


def mutual_ratio_matches(desc0, desc1, ratio_threshold):
    """Mutual nearest neighbours passing the ratio test in both directions; score = 1 - ratio."""
    if len(desc0) < 2 or len(desc1) < 2:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0, np.float32)
    distances = torch.cdist(torch.from_numpy(desc0)[None], torch.from_numpy(desc1)[None])[0]
    dist01, nearest01 = distances.topk(2, dim=1, largest=False)
    dist10, nearest10 = distances.topk(2, dim=0, largest=False)
    ratio01 = dist01[:, 0] / dist01[:, 1].clamp(min=1e-12)
    ratio10 = dist10[0] / dist10[1].clamp(min=1e-12)
    rows = torch.arange(len(desc0))
    mutual = nearest10[0, nearest01[:, 0]] == rows
    keep = mutual & (ratio01 < ratio_threshold) & (ratio10[nearest01[:, 0]] < ratio_threshold)
    return rows[keep].numpy(), nearest01[keep, 0].numpy(), (1 - ratio01[keep]).numpy().astype(np.float32)
