"""ASpanFormer's flow loss, and the training-side outputs of the network that the losses read."""
import math

import pytest
import torch

from scenes_hloc.losses.aspan_flow import flow_loss
from scenes_hloc.models.aspanformer import ASpanFormer, network_config


def flows_at_ground_truth(layers=2, hw0=(2, 3), hw1=(3, 2)):
    """Flows that point exactly at the ground truth of pairs (b=0, i=1, j=4), (b=0, i=5, j=0), log var 0."""
    flow0 = torch.zeros(layers, 1, *hw0, 4)
    flow1 = torch.zeros(layers, 1, *hw1, 4)
    data = {"predict_flow": (flow0, flow1), "hw0_c": hw0, "hw1_c": hw1,
            "spv_b_ids": torch.tensor([0, 0]), "spv_i_ids": torch.tensor([1, 5]), "spv_j_ids": torch.tensor([4, 0])}
    for i, j in ((1, 4), (5, 0)):
        flow0[:, 0, i // hw0[1], i % hw0[1], :2] = torch.tensor([j % hw1[1], j // hw1[1]], dtype=torch.float32)
        flow1[:, 0, j // hw1[1], j % hw1[1], :2] = torch.tensor([i % hw0[1], i // hw0[1]], dtype=torch.float32)
    return data


def test_zero_at_exact_flow_with_unit_variance():
    assert flow_loss(flows_at_ground_truth()).item() == pytest.approx(0.0, abs=1e-7)


def test_gaussian_nll_value_and_weighting():
    data = flows_at_ground_truth(layers=2)
    flow0, flow1 = data["predict_flow"]
    # layer 1, image0 cell 1: x off by 2 with log var x = log 4 -> log 4 + 4/4 on one of 2 pairs x 2 axes
    flow0[1, 0, 0, 1, 0] += 2.0
    flow0[1, 0, 0, 1, 2] = math.log(4.0)
    direction0 = (math.log(4.0) + 1.0) / 4
    expected = 0.1 * 0.1 * 0.5 * direction0  # weight applied twice, mean of the two directions
    assert flow_loss(data).item() == pytest.approx(expected, rel=1e-6)
    assert flow_loss(data, weight=1.0).item() == pytest.approx(0.5 * direction0, rel=1e-6)


def test_log_variance_is_driven_to_the_squared_error():
    data = flows_at_ground_truth(layers=1)
    flow0, flow1 = data["predict_flow"]
    flow0[0, 0, 0, 1, 0] += 3.0
    log_var = torch.zeros((), requires_grad=True)
    optimizer = torch.optim.SGD([log_var], lr=1.0)
    for _ in range(300):
        flow0[0, 0, 0, 1, 2] = log_var
        optimizer.zero_grad()
        flow_loss({**data, "predict_flow": (flow0.clone(), flow1)}, weight=1.0).backward()
        optimizer.step()
        flow0 = flow0.detach()
    assert log_var.item() == pytest.approx(math.log(9.0), abs=1e-2)


def test_no_ground_truth_gives_attached_zero():
    data = flows_at_ground_truth()
    data["predict_flow"] = tuple(flow.requires_grad_() for flow in data["predict_flow"])
    data.update(spv_b_ids=torch.zeros(0, dtype=torch.long), spv_i_ids=torch.zeros(0, dtype=torch.long),
                spv_j_ids=torch.zeros(0, dtype=torch.long))
    loss = flow_loss(data)
    loss.backward()
    assert loss.item() == 0.0 and data["predict_flow"][0].grad is not None


def test_training_forward_outputs_feed_the_losses():
    """Train mode with ground-truth pairs: log confidences, flows and fine expectations with std, all
    differentiable; the flow loss reaches the flow decoders."""
    torch.manual_seed(0)
    config = network_config("indoor")
    config["coarse"]["train_pad_num_gt_min"] = 8
    net = ASpanFormer(config).train()
    n, (h, w) = 2, (128, 160)
    data = {"image0": torch.rand(n, 1, h, w), "image1": torch.rand(n, 1, h, w),
            "spv_b_ids": torch.tensor([0, 0, 1]), "spv_i_ids": torch.tensor([21, 45, 100]),
            "spv_j_ids": torch.tensor([22, 47, 99])}
    net(data)
    length = (h // 8) * (w // 8)
    assert data["conf_matrix"].shape == data["log_conf_matrix"].shape == (n, length, length)
    assert data["log_conf_matrix"].requires_grad
    flow0, flow1 = data["predict_flow"]
    assert flow0.shape == flow1.shape == (4, n, h // 8, w // 8, 4) and flow0.requires_grad
    assert data["expec_f"].shape == (len(data["b_ids"]), 3) and len(data["b_ids"]) >= 8
    assert (data["expec_f"][:, 2] > 0).all() and data["expec_f"].requires_grad
    loss = flow_loss(data) + data["expec_f"].sum() - data["log_conf_matrix"][0, 21, 22]
    loss.backward()
    for layer in net.loftr_coarse.layers:
        assert layer.flow_decoder[2].weight.grad.abs().sum() > 0
    assert net.coarse_matching.temperature.grad is not None
    assert net.loftr_fine.layers[1].mlp[2].weight.grad.abs().sum() > 0
