"""ASpanFormer's coarse transformer (``loftr_coarse``): a flow initialiser on the ds-pooled grids, then
global-local layers that decode a flow with uncertainty from a separate flow feature and attend around it.

Both images are updated simultaneously from the previous pair in every layer. Grids are ``[N, C, H, W]``;
images may have different sizes.
"""
import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import merge
from .aspanformer_attention import HierachicalAttention, LayerNorm2d, full_attention, min_pool

default_config = {
    "d_model": 256,
    "d_flow": 128,
    "nhead": 8,
    "nsample": [2, 8],       # query group size, samples per axis
    "radius_scale": 5,
    "ini_layer_num": 2,
    "layer_num": 4,
}


class InitialMessageLayer(nn.Module):
    """Cross attention with position-augmented values (key names of the release's messageLayer_ini)."""

    def __init__(self, d_model, d_flow, num_heads):
        super().__init__()
        self.num_heads = num_heads
        self.q_proj = nn.Conv1d(d_model, d_model, 1, bias=False)
        self.k_proj = nn.Conv1d(d_model, d_model, 1, bias=False)
        self.v_proj = nn.Conv1d(d_model + d_flow, d_model, 1, bias=False)
        self.merge_head = nn.Conv1d(d_model, d_model, 1, bias=False)
        self.merge_f = nn.Sequential(
            nn.Conv2d(2 * d_model, 2 * d_model, 1, bias=False), nn.ReLU(inplace=True),
            nn.Conv2d(2 * d_model, d_model, 1, bias=False))
        self.norm1 = LayerNorm2d(d_model)
        self.norm2 = LayerNorm2d(d_model)

    def forward(self, feat0, feat1, pos0, pos1, mask0=None, mask1=None):
        """feat*: [N, C, H*, W*], pos*: [N, Cf, H*, W*], mask*: [N, H*, W*] or None -> updated (feat0, feat1)."""
        return (self.update(feat0, feat1, pos1, mask0, mask1),
                self.update(feat1, feat0, pos0, mask1, mask0))

    def update(self, target, source, source_pos, target_mask, source_mask):
        n, _, h, w = target.shape
        query = self.q_proj(target.flatten(2))
        key = self.k_proj(source.flatten(2))
        value = self.v_proj(torch.cat([source, source_pos], 1).flatten(2))
        message = full_attention(query, key, value, self.num_heads,
                                 target_mask.flatten(1) if target_mask is not None else None,
                                 source_mask.flatten(1) if source_mask is not None else None)
        message = self.merge_head(message).reshape(n, -1, h, w)
        return target + self.norm2(self.merge_f(torch.cat([target, self.norm1(message)], 1)))


class FlowInitializer(nn.Module):
    """Coarsest-level attention on grids pooled by ``ds``; splits the result into a visual update and the
    initial flow feature (key names of the release's flow_initializer)."""

    def __init__(self, d_model, d_flow, num_heads, num_layers):
        super().__init__()
        self.d_model = d_model
        self.layers_coarse = nn.ModuleList([InitialMessageLayer(d_model, d_flow, num_heads) for _ in range(num_layers)])
        self.decoupler = nn.Conv2d(d_model, d_model + d_flow, 1)
        self.up_merge = nn.Conv2d(2 * d_model, d_model, 1)

    def forward(self, feat0, feat1, pos0, pos1, mask0=None, mask1=None, ds0=(1, 1), ds1=(1, 1)):
        """feat*: [N, C, H*, W*], pos*: [N, Cf, H*, W*], mask*: [N, H*, W*] or None; H*, W* divisible by ds*.

        Returns (feat0, feat1) [N, C, H*, W*] and the flow features (flow0, flow1) [N, Cf, H*, W*].
        """
        pooled = [F.avg_pool2d(feat0, ds0, ds0), F.avg_pool2d(feat1, ds1, ds1)]
        pooled_pos = [F.avg_pool2d(pos0, ds0, ds0), F.avg_pool2d(pos1, ds1, ds1)]
        pooled_mask = [min_pool(mask0, ds0) if mask0 is not None else None,
                       min_pool(mask1, ds1) if mask1 is not None else None]
        for layer in self.layers_coarse:
            pooled = list(layer(*pooled, *pooled_pos, *pooled_mask))
        outputs = []
        for feat, sub, ds in ((feat0, pooled[0], ds0), (feat1, pooled[1], ds1)):
            decoupled = F.interpolate(self.decoupler(sub), scale_factor=tuple(float(s) for s in ds),
                                      mode="bilinear", align_corners=False)
            visual, flow_feature = decoupled[:, :self.d_model], decoupled[:, self.d_model:]
            outputs.append((feat + self.up_merge(torch.cat([feat, visual], 1)), flow_feature))
        (feat0, flow0), (feat1, flow1) = outputs
        return feat0, feat1, flow0, flow1


class GlobalLocalMessageLayer(nn.Module):
    """Decodes each image's flow, attends globally-locally around it and updates the features (and, unless
    last, the flow features); key names of the release's messageLayer_gla."""

    def __init__(self, d_model, d_flow, num_heads, nsample, radius_scale, update_flow):
        super().__init__()
        self.d_model = d_model
        self.update_flow = update_flow
        self.flow_decoder = nn.Sequential(
            nn.Conv1d(d_flow, d_flow // 2, 1, bias=False), nn.ReLU(inplace=True), nn.Conv1d(d_flow // 2, 4, 1, bias=False))
        self.attention = HierachicalAttention(d_model, num_heads, nsample[0], nsample[1], radius_scale)
        self.q_proj = nn.Conv1d(d_model, d_model, 1, bias=False)
        self.k_proj = nn.Conv1d(d_model, d_model, 1, bias=False)
        self.v_proj = nn.Conv1d(d_model + d_flow, d_model, 1, bias=False)
        target_dim = d_model + (d_flow if update_flow else 0)
        self.merge_f = nn.Sequential(
            nn.Conv2d(d_model + target_dim, d_model + d_flow, 1, bias=False), nn.ReLU(inplace=True),
            nn.Conv2d(d_model + d_flow, target_dim, 3, padding=1, bias=False))
        self.norm1 = LayerNorm2d(d_model)
        self.norm2 = LayerNorm2d(target_dim)

    def decode_flow(self, flow_feature, target_size):
        """flow_feature: [N, Cf, H, W] -> [N, H, W, 4]: (x, y) in the other image's cells, log var (x, y)."""
        n, _, h, w = flow_feature.shape
        out = self.flow_decoder(flow_feature.flatten(2)).transpose(1, 2).reshape(n, h, w, 4)
        extent = out.new_tensor([target_size[1], target_size[0]])
        return torch.cat([torch.sigmoid(out[..., :2]) * extent, out[..., 2:]], -1)

    def forward(self, feat0, feat1, flow_feature0, flow_feature1, pos0, pos1, mask0=None, mask1=None, ds0=(1, 1), ds1=(1, 1)):
        """feat*: [N, C, H*, W*], flow_feature*: [N, Cf, H*, W*], pos*: [N, Cf, H*, W*], mask* [N, H*, W*] or None.

        Returns updated feat0, feat1, flow_feature0, flow_feature1 (the flow features unchanged in the last
        layer) and the flows decoded from the *input* flow features, flow0 [N, H0, W0, 4], flow1 [N, H1, W1, 4].
        """
        flow0 = self.decode_flow(flow_feature0, feat1.shape[2:])
        flow1 = self.decode_flow(flow_feature1, feat0.shape[2:])
        # the flow steers the sampling only; its loss trains the decoder
        new_feat0, new_flow_feature0 = self.update(feat0, feat1, flow0.detach(), flow_feature0, pos1, mask0, mask1, ds0, ds1)
        new_feat1, new_flow_feature1 = self.update(feat1, feat0, flow1.detach(), flow_feature1, pos0, mask1, mask0, ds1, ds0)
        return new_feat0, new_feat1, new_flow_feature0, new_flow_feature1, flow0, flow1

    def update(self, target, source, flow, flow_feature, source_pos, target_mask, source_mask, ds_target, ds_source):
        n, _, h, w = target.shape
        query = self.q_proj(target.flatten(2))
        key = self.k_proj(source.flatten(2))
        value = self.v_proj(torch.cat([source, source_pos], 1).flatten(2))
        message = self.attention(query, key, value, flow, (h, w), source.shape[2:], target_mask, source_mask,
                                 ds_target, ds_source).reshape(n, -1, h, w)
        residual = torch.cat([target, flow_feature], 1) if self.update_flow else target
        residual = residual + self.norm2(self.merge_f(torch.cat([residual, self.norm1(message)], 1)))
        if self.update_flow:
            return residual[:, :self.d_model], residual[:, self.d_model:]
        return residual, flow_feature


class CoarseFlowTransformer(nn.Module):
    """``loftr_coarse``: flow initialiser, then ``layer_num`` global-local layers (all but the last update
    the flow feature)."""

    def __init__(self, config=None):
        super().__init__()
        self.config = conf = merge(default_config, config, source="aspanformer coarse transformer config")
        d_model, d_flow = conf["d_model"], conf["d_flow"]
        self.pos_transform = nn.Conv2d(d_model, d_flow, 1, bias=False)
        self.ini_layer = FlowInitializer(d_model, d_flow, conf["nhead"], conf["ini_layer_num"])
        self.layers = nn.ModuleList([
            GlobalLocalMessageLayer(d_model, d_flow, conf["nhead"], conf["nsample"], conf["radius_scale"],
                                    update_flow=index < conf["layer_num"] - 1)
            for index in range(conf["layer_num"])])

    def forward(self, feat0, feat1, pe0, pe1, mask0=None, mask1=None, ds0=(1, 1), ds1=(1, 1)):
        """feat*: [N, C, H*, W*] (with position encoding added), pe*: [1, C, H*, W*]; mask*: [N, H*, W*]
        (True = valid) or None; ds*: coarsest-level pooling per image.

        Returns feat0 [N, C, H0, W0], feat1 [N, C, H1, W1] and the flows decoded by every layer,
        flow0 [layers, N, H0, W0, 4], flow1 [layers, N, H1, W1, 4] (x, y in the other image's cells, log var x, y).
        """
        n = feat0.shape[0]
        pos0 = self.pos_transform(pe0).expand(n, -1, -1, -1)
        pos1 = self.pos_transform(pe1).expand(n, -1, -1, -1)
        feat0, feat1, flow_feature0, flow_feature1 = self.ini_layer(feat0, feat1, pos0, pos1, mask0, mask1, ds0, ds1)
        flows0, flows1 = [], []
        for layer in self.layers:
            feat0, feat1, flow_feature0, flow_feature1, flow0, flow1 = layer(
                feat0, feat1, flow_feature0, flow_feature1, pos0, pos1, mask0, mask1, ds0, ds1)
            flows0.append(flow0)
            flows1.append(flow1)
        return feat0, feat1, torch.stack(flows0), torch.stack(flows1)
