"""ASpanFormer's flow loss: Gaussian negative log-likelihood of every global-local layer's flow prediction
at the ground-truth coarse matches, both directions.

For a ground-truth pair (b, i, j) the flow of image0's cell i must point at image1's cell j, given as its
grid index (j mod W1c, j div W1c), and the flow of image1's cell j at image0's cell i. Per layer and
direction the loss is the mean over pairs and both axes of ``logvar + exp(-logvar) (gt - pred)²``.
"""
import torch

FLOW_WEIGHT = 0.1


def cell_coordinates(ids, width):
    """[M] flat cell ids -> [M, 2] (x, y) grid indices."""
    return torch.stack([ids % width, ids // width], -1)


def direction_loss(flow, b_ids, source_ids, target_ids, source_width, target_width):
    """flow: [layers, N, H, W, 4] -> [layers] NLL of the predictions at the source cells."""
    layers = flow.shape[0]
    predicted = flow.flatten(2, 3)[:, b_ids, source_ids]
    target = cell_coordinates(target_ids, target_width).to(flow.dtype).expand(layers, -1, -1)
    log_var = predicted[..., 2:]
    return (log_var + torch.exp(-log_var) * (target - predicted[..., :2]) ** 2).mean((1, 2))


def flow_loss(data, weight=FLOW_WEIGHT, pairs=None):
    """Total flow loss of a forward's data dict (scalar).

    Reads predict_flow = (flow0 [layers, N, H0c, W0c, 4], flow1 [layers, N, H1c, W1c, 4]), hw0_c, hw1_c and
    the coarse pairs ``pairs`` = (b_ids, i_ids, j_ids) [M] — by default the ground truth spv_b_ids,
    spv_i_ids, spv_j_ids; SCENES passes its pseudo ground truth. As in the released training code the
    weight is applied twice (per layer and to the sum), so each layer counts ``weight²`` times the mean
    of its two directions. Zero (still attached to the graph) without pairs.
    """
    flow0, flow1 = data["predict_flow"]
    b_ids, i_ids, j_ids = pairs if pairs is not None else (data["spv_b_ids"], data["spv_i_ids"], data["spv_j_ids"])
    if len(b_ids) == 0:
        return 0.0 * (flow0.sum() + flow1.sum())
    width0, width1 = data["hw0_c"][1], data["hw1_c"][1]
    per_layer = 0.5 * (direction_loss(flow0, b_ids, i_ids, j_ids, width0, width1)
                       + direction_loss(flow1, b_ids, j_ids, i_ids, width1, width0))
    return weight * (weight * per_layer).sum()
