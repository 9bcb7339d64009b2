"""SCENES for a sparse matcher (LightGlue): the coarse argmax rule of ``losses.epipolar`` transplanted to keypoints.

Beyond the paper (which says the method is not limited to detector-free matchers but shows none other). For each
image0 keypoint, the target is the image1 keypoint of highest assignment score among those within ``band`` pixels of
its epipolar line, or "unmatched" when none is; image1 keypoints within the band of no image0 keypoint's line are
unmatched too. LightGlue's log-assignment gets the negative log-likelihood of those targets in its own training's
form: matched and unmatched terms balanced by ``balance``. Coordinates are pixels of the network's inputs; F maps
image0 to image1 (x1ᵀ F x0 = 0).
"""
import torch

from .epipolar import signed_line_distance

defaults = {
    "band": 3.0,  # px at the input: LightGlue's own ground truth counts reprojections within 3 px
    "balance": 0.5,  # weight of the matched term against the mean of the two unmatched terms
}


def keypoint_line_distances(kpts0, kpts1, F):
    """Distance [M, N] (px) of each image1 keypoint kpts1 [N, 2] to the epipolar line F·x0 of each kpts0 [M, 2]."""
    return signed_line_distance(F[None], kpts0, kpts1)[0][0].abs()


def keypoint_targets(kpts0, kpts1, F, scores, band=defaults["band"]):
    """The pseudo ground truth: (targets0 [M] long, an index into kpts1 or -1 for unmatched; unmatched1 [N] bool).

    scores: [M, N] the matcher's log-probabilities of each pair matching (ties: the lowest index).
    """
    on_band = keypoint_line_distances(kpts0.double(), kpts1.double(), F.double()) <= band
    best = scores.detach().masked_fill(~on_band, -torch.inf).argmax(1)
    targets0 = torch.where(on_band.any(1), best, torch.full_like(best, -1))
    return targets0, ~on_band.any(0)


def _mean(values, like):
    return values.mean() if len(values) else like.sum() * 0


def assignment_loss(log_assignment, targets0, unmatched1, balance=defaults["balance"]):
    """balance·(matched NLL) + (1 − balance)·(mean of the two unmatched NLLs) of log_assignment [M + 1, N + 1]
    (its last row and column: the log-probabilities of being unmatched). An empty term counts 0."""
    m, n = log_assignment.shape[0] - 1, log_assignment.shape[1] - 1
    matched = targets0 >= 0
    positive = -log_assignment[:m][matched, targets0[matched]]
    unmatched0 = -log_assignment[:m, n][~matched]
    unmatched1 = -log_assignment[m, :n][unmatched1]
    return (balance * _mean(positive, log_assignment)
            + (1 - balance) * (_mean(unmatched0, log_assignment) + _mean(unmatched1, log_assignment)) / 2)
