"""LoFTR-family coarse matching: dual-softmax, threshold, border removal, mutual nearest neighbours.

Shared by MatchFormer (similarity divided by a fixed temperature), ASpanFormer and XFeat-LoFTR (similarity
multiplied by the learnable scalar ``temperature``). Writes LoFTR's data-dict keys so that fine matching and the
training losses can consume them. Without gradients the matches come from two passes over row blocks of the
similarities, the second over the rows and columns that can hold a match only, so matching never holds the
[N, L, S] matrices (unless the config's ``conf_matrix`` asks for them).
"""
import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import merge

default_config = {
    "thr": 0.2,
    "border_rm": 2,
    "match_type": "dual_softmax",
    "dsmax_temperature": 0.1,        # similarity / 0.1 (MatchFormer)
    "learnable_temperature": False,  # True: similarity * parameter ``temperature`` (ASpanFormer)
    "initial_temperature": 10.0,     # the learnable temperature's start (ASpanFormer's 10)
    "train_coarse_percent": 0.2,
    "train_pad_num_gt_min": 200,
    # write conf_matrix [N, L, S] without gradients too (the LoFTR contract); the hloc matcher needs only the
    # matches and turns it off: at 1024 px the matrix is 600 MB that the two streamed passes never hold
    "conf_matrix": True,
}

MASKED_LOGIT = -1e9
FLOAT32_MIN_LOG = -87.0  # exp of it ≈ 1.6e-38, just above float32's smallest normal number
# the row blocks of the streamed dual-softmax (341 rows of a 1024 px pair's 12,288 columns): on a 2-core CPU, 2 MiB
# blocks were slower on both real pairs timed (0.52 and 0.98 s against 0.43 and 0.72 s: fewer, larger matrix
# products), 64 MiB ones within the noise (0.54 and 0.53 s); benchmarks/bench_coarse_matching.py varies it
BLOCK_BYTES = 1 << 24


def border_allowed(mask, height, width, border):
    """[N, H*W] bool: cells at least ``border`` cells away from the (valid) grid edge.

    mask: [N, H*W] padding mask (True = valid) or None; the far edges are the valid extent.
    """
    ys = torch.arange(height * width, device=mask.device if mask is not None else "cpu") // width
    xs = torch.arange(height * width, device=ys.device) % width
    if mask is None:
        h_valid = torch.full((1, 1), height, device=ys.device)
        w_valid = torch.full((1, 1), width, device=ys.device)
    else:
        grid = mask.view(-1, height, width)
        h_valid = grid.sum(1).max(-1).values[:, None]
        w_valid = grid.sum(2).max(-1).values[:, None]
    return (ys >= border) & (xs >= border) & (ys < h_valid - border) & (xs < w_valid - border)


def first_argmax(x, width=64):
    """(max, index of its first occurrence) along dim 1 of [R, S], as ``x.max(1)``.

    torch's arg-reductions do not vectorise on the CPU (a fifth of a second per 1024 px pair's coarse matrix);
    the maxima of 64-column chunks do, so the chunk holding each row's maximum is found first, then the column
    inside it. The columns past the last whole chunk are compared after (strictly greater wins, so ties keep
    the first occurrence).
    """
    rows, columns = x.shape
    whole = columns // width * width
    if whole == 0:
        return x.max(1)
    chunks = x[:, :whole].view(rows, -1, width)
    chunk_max = chunks.amax(2)
    best_chunk = chunk_max.argmax(1)
    inside = chunks[torch.arange(rows, device=x.device), best_chunk].argmax(1)
    best, index = chunk_max.gather(1, best_chunk[:, None])[:, 0], best_chunk * width + inside
    if whole < columns:
        tail_best, tail_index = x[:, whole:].max(1)
        later = tail_best > best
        best, index = torch.where(later, tail_best, best), torch.where(later, tail_index + whole, index)
    return best, index


def row_blocks(length, columns):
    """Row slices of [rows, columns] float32 blocks of about ``BLOCK_BYTES``."""
    step = max(8, BLOCK_BYTES // (4 * max(columns, 1)))
    return [slice(r, min(r + step, length)) for r in range(0, length, step)]


def similarity_blocks(f0, f1, valid, out=None):
    """Yield (b, rows, sim) over ``f0 @ f1ᵀ`` ([N, L, C] x [N, S, C]) block by block, masked to -1e9 where not
    ``valid`` [N, L, S]; each block is written into ``out`` [N, L, S] where given, else into one reused buffer."""
    n, length, _ = f0.shape
    blocks = row_blocks(length, f1.shape[1])
    if not blocks or not f1.shape[1]:
        return
    buffer = None if out is not None else f0.new_empty(blocks[0].stop, f1.shape[1])
    for b in range(n):
        f1_t = f1[b].t()
        for rows in blocks:
            target = out[b, rows] if out is not None else buffer[:rows.stop - rows.start]
            sim = torch.matmul(f0[b, rows], f1_t, out=target)
            if valid is not None:
                sim.masked_fill_(~valid[b, rows], MASKED_LOGIT)
            yield b, rows, sim


def dual_softmax_normalisers(f0, f1, valid):
    """log-sum-exp of every row [N, L, 1] and every column [N, 1, S] of ``sim = f0 @ f1ᵀ`` (masked as in
    ``similarity_blocks``), and their maxima (same shapes), without holding ``sim``: log(softmax(sim, 1) *
    softmax(sim, 2)) is then ``2 sim - row - column``. No autograd.

    Where Cauchy-Schwarz bounds every similarity by B = max|f0| max|f1| with 2B inside float32's exp range
    (cosines times a temperature under 43, as XFeat-LoFTR's), exp(sim - B) neither overflows nor falls
    below the normal range, and one exp serves the row and the column sums. Otherwise (unbounded features,
    masks) each row is shifted by its maximum and each column by a running one (online softmax): two exps.
    """
    n, length, _ = f0.shape
    source = f1.shape[1]
    row, row_max = f0.new_empty(n, length, 1), f0.new_empty(n, length, 1)
    column_sum = f0.new_zeros(n, 1, source)
    column_max = f0.new_full((n, 1, source), float("-inf"))
    bound = float(f0.norm(dim=-1).amax() * f1.norm(dim=-1).amax()) if length and source else 0.0
    if valid is None and 2 * bound < -FLOAT32_MIN_LOG:
        for b, rows, sim in similarity_blocks(f0, f1, None):
            torch.amax(sim, 1, keepdim=True, out=row_max[b, rows])
            torch.maximum(column_max[b], sim.amax(0, keepdim=True), out=column_max[b])
            weights = sim.sub_(bound).exp_()
            torch.sum(weights, 1, keepdim=True, out=row[b, rows])
            column_sum[b] += weights.sum(0, keepdim=True)
        return row.log_().add_(bound), column_sum.log_().add_(bound), row_max, column_max
    for b, rows, sim in similarity_blocks(f0, f1, valid):
        block_max = row_max[b, rows] = sim.amax(1, keepdim=True)
        row[b, rows] = block_max + torch.exp(sim - block_max).sum(1, keepdim=True).log()
        new_max = torch.maximum(column_max[b], sim.amax(0, keepdim=True))
        column_sum[b].mul_(torch.exp(column_max[b] - new_max)).add_(torch.exp(sim - new_max).sum(0, keepdim=True))
        column_max[b] = new_max
    return row, column_sum.log_().add_(column_max), row_max, column_max


def match_candidates(normalisers, threshold):
    """(rows [N, L], columns [N, S]) bool: those that can hold a match above ``threshold`` (None if it is 0).

    A confidence is a row softmax times a column softmax, each at most 1, so it is below both: a match needs its
    row's best row softmax, exp(row max - row), and its column's best column softmax above the threshold. A
    column's best confidence is then always in a candidate row, so the mutual-nearest-neighbour test over the
    candidates alone keeps exactly the matches of the whole matrix. On real pairs at 1024 px a fifth of the rows
    and of the columns are candidates, so the second pass costs about a twentieth of the first.
    """
    if threshold <= 0:
        return None
    row, column, row_max, column_max = normalisers
    limit = math.log(threshold) - 1e-4  # slack for float rounding: a candidate too many, never one too few
    return (row_max - row)[..., 0] > limit, (column_max - column)[:, 0] > limit


def log_confidence_blocks(f0, f1, valid, normalisers, out=None, candidates=None):
    """Yield (b, rows, columns, block) of log(softmax(sim, 1) * softmax(sim, 2)) from ``dual_softmax_normalisers``:
    over every row block (rows a slice, columns None: all), into ``out`` [N, L, S] where given; or over the
    ``candidates`` of ``match_candidates`` only (rows and columns: index tensors)."""
    row, column = normalisers[:2]
    if candidates is None:
        for b, rows, sim in similarity_blocks(f0, f1, valid, out):
            yield b, rows, None, sim.mul_(2).sub_(row[b, rows]).sub_(column[b])
        return
    for b in range(f0.shape[0]):
        row_ids, column_ids = (chosen[b].nonzero()[:, 0] for chosen in candidates)
        sub_valid = None if valid is None else valid[b][row_ids][:, column_ids][None]
        for _, rows, sim in similarity_blocks(f0[b, row_ids][None], f1[b, column_ids][None], sub_valid):
            ids = row_ids[rows]
            yield b, ids, column_ids, sim.mul_(2).sub_(row[b, ids]).sub_(column[b, :, column_ids])


def matrix_blocks(matrix):
    """(b, rows, None, block) over an [N, L, S] matrix held whole, in the row blocks of ``similarity_blocks``."""
    for b in range(matrix.shape[0]):
        for rows in row_blocks(matrix.shape[1], matrix.shape[2]):
            yield b, rows, None, matrix[b, rows]


def best_of_blocks(blocks, n, length, source, device):
    """Each row's best log confidence and its column [N, L] (the first on ties), each column's best [N, S], from
    the (b, rows, columns, block) of ``log_confidence_blocks`` or ``matrix_blocks``; -inf where no block reached."""
    row_best = torch.full((n, length), float("-inf"), device=device)
    column_best = torch.full((n, source), float("-inf"), device=device)
    j_best = torch.zeros(n, length, dtype=torch.long, device=device)
    for b, rows, columns, block in blocks:
        best, index = first_argmax(block)
        row_best[b, rows] = best
        if columns is None:
            j_best[b, rows] = index
            torch.maximum(column_best[b], block.amax(0), out=column_best[b])
        else:
            j_best[b, rows] = columns[index]
            column_best[b, columns] = torch.maximum(column_best[b, columns], block.amax(0))
    return row_best, j_best, column_best


class CoarseMatching(nn.Module):
    def __init__(self, config=None):
        super().__init__()
        self.config = merge(default_config, config, source="coarse_matching config")
        if self.config["match_type"] != "dual_softmax":
            raise ValueError(f"Unsupported coarse match_type '{self.config['match_type']}' (only dual_softmax)")
        if self.config["learnable_temperature"]:
            self.temperature = nn.Parameter(torch.tensor(float(self.config["initial_temperature"])))

    def similarity_scale(self, channels):
        if self.config["learnable_temperature"]:
            return self.temperature / channels
        return 1.0 / (channels * self.config["dsmax_temperature"])

    def forward(self, feat_c0, feat_c1, data, mask_c0=None, mask_c1=None):
        """feat_c0: [N, L, C], feat_c1: [N, S, C] (unscaled); mask_c0: [N, L], mask_c1: [N, S] (True = valid).

        Writes conf_matrix [N, L, S] (with gradients, or where the config's conf_matrix is on) and, with
        gradients, log_conf_matrix; b_ids, i_ids, j_ids [M'] (with training pads); gt_mask [M'];
        m_bids, mkpts0_c, mkpts1_c [M, 2] (cell top-left corners in input pixels), mconf [M].
        Similarities and confidences are always computed in float32.
        """
        with torch.autocast(device_type=feat_c0.device.type, enabled=False):
            # (f0/√C)·(f1/√C)/T folded into one scale on the image0 side
            f0 = feat_c0.float() * self.similarity_scale(feat_c0.shape[-1])
            f1 = feat_c1.float()
            valid = mask_c0[:, :, None] & mask_c1[:, None, :] if mask_c0 is not None else None
            training = torch.is_grad_enabled() and (f0.requires_grad or f1.requires_grad)
            kept = None
            if training:
                sim = f0 @ f1.transpose(1, 2)
                if valid is not None:
                    sim = sim.masked_fill(~valid, MASKED_LOGIT)
                # training: log-space confidences keep a gradient where the product underflows
                log_conf = F.log_softmax(sim, 1) + F.log_softmax(sim, 2)
                data["log_conf_matrix"] = log_conf
                # exp below float32's range is 3x slower (and underflows to 0 anyway)
                data["conf_matrix"] = log_conf.clamp(min=FLOAT32_MIN_LOG).exp()
                blocks = matrix_blocks(log_conf.detach())
            else:
                normalisers = dual_softmax_normalisers(f0, f1, valid)
                if self.config["conf_matrix"]:
                    kept = f0.new_empty(f0.shape[0], f0.shape[1], f1.shape[1])
                    blocks = log_confidence_blocks(f0, f1, valid, normalisers, kept)
                else:
                    candidates = match_candidates(normalisers, self.config["thr"])
                    blocks = log_confidence_blocks(f0, f1, valid, normalisers, candidates=candidates)
            with torch.no_grad():
                best = best_of_blocks(blocks, f0.shape[0], f0.shape[1], f1.shape[1], f0.device)
            if kept is not None:
                data["conf_matrix"] = kept.clamp_(min=FLOAT32_MIN_LOG).exp_()
        data.update(self.extract_matches(*best, data, mask_c0, mask_c1))

    @torch.no_grad()
    def extract_matches(self, row_best, j_best, column_best, data, mask_c0, mask_c1):
        """Mutual-NN matches above threshold from ``best_of_blocks``' log confidences; with ``spv_*`` ids in
        training, pads with ground truth.

        A row whose best column is also that column's best is a match; this equals LoFTR's
        ``conf == row max & conf == col max`` mask except for exactly tied confidences.
        """
        h0c, w0c = data["hw0_c"]
        h1c, w1c = data["hw1_c"]
        row_conf = row_best.exp()
        matched = (row_conf > self.config["thr"]) & (row_best == column_best.gather(1, j_best))
        border = self.config["border_rm"]
        if border > 0:
            allowed0 = border_allowed(mask_c0, h0c, w0c, border).to(row_best.device)
            allowed1 = border_allowed(mask_c1, h1c, w1c, border).to(row_best.device)
            matched &= allowed0 & allowed1.expand(row_best.shape[0], -1).gather(1, j_best)
        b_ids, i_ids = matched.nonzero(as_tuple=True)
        j_ids = j_best[b_ids, i_ids]
        mconf = row_conf[b_ids, i_ids]

        if self.training and "spv_b_ids" in data:
            shape = (*j_best.shape, column_best.shape[1])
            b_ids, i_ids, j_ids, mconf = self.pad_with_ground_truth(b_ids, i_ids, j_ids, mconf, data, mask_c0, mask_c1,
                                                                    shape)

        scale = data["hw0_i"][0] / h0c
        scale0 = scale * data["scale0"][b_ids] if "scale0" in data else scale
        scale1 = scale * data["scale1"][b_ids] if "scale1" in data else scale
        mkpts0_c = torch.stack([i_ids % w0c, i_ids // w0c], 1) * scale0
        mkpts1_c = torch.stack([j_ids % w1c, j_ids // w1c], 1) * scale1
        predicted = mconf != 0
        return {
            "b_ids": b_ids, "i_ids": i_ids, "j_ids": j_ids, "gt_mask": mconf == 0,
            "m_bids": b_ids[predicted], "mkpts0_c": mkpts0_c[predicted], "mkpts1_c": mkpts1_c[predicted],
            "mconf": mconf[predicted],
        }

    def pad_with_ground_truth(self, b_ids, i_ids, j_ids, mconf, data, mask_c0, mask_c1, shape):
        """Training: keep a random subset of predictions and add random ground-truth pairs (mconf 0).

        A batch whose depth samples found no ground-truth cell (no overlap, empty depth) keeps predictions
        only, up to the whole budget.
        """
        n, length, source = shape  # of the [N, L, S] confidences
        if mask_c0 is None:
            max_candidates = n * max(length, source)
        else:
            max_candidates = int(torch.minimum(mask_c0.sum(-1), mask_c1.sum(-1)).sum())
        n_train = int(max_candidates * self.config["train_coarse_percent"])
        pad_min = self.config["train_pad_num_gt_min"]
        if pad_min >= n_train:
            raise ValueError(f"train_pad_num_gt_min ({pad_min}) must be below the training match budget ({n_train})")
        device = b_ids.device
        n_pred, n_gt = len(b_ids), len(data["spv_b_ids"])
        budget = n_train - pad_min if n_gt else n_train
        if n_pred <= budget:
            keep = torch.arange(n_pred, device=device)
        else:
            keep = torch.randint(n_pred, (budget,), device=device)
        if n_gt:
            gt_pick = torch.randint(n_gt, (max(n_train - n_pred, pad_min),), device=device)
        else:
            gt_pick = torch.zeros(0, dtype=torch.long, device=device)
        gt_conf = torch.zeros(n_gt, device=device)
        return [torch.cat([pred[keep], gt[gt_pick]]) for pred, gt in (
            (b_ids, data["spv_b_ids"]), (i_ids, data["spv_i_ids"]), (j_ids, data["spv_j_ids"]), (mconf, gt_conf))]
