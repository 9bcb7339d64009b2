"""VGG16-NetVLAD with whitening, loading the MatConvNet checkpoint hloc uses (Pitts30k / TokyoTM).

Layout of the ``.mat`` (scipy ``loadmat(struct_as_record=False, squeeze_me=True)``): ``net.layers``
0..28 align with VGG16's ``features`` without its last ReLU and max-pool (conv weights
``[W (S x S x IN x OUT), b]``); ``layers[30].weights`` = [assignment D x K, centres D x K, stored
negated]; ``layers[33].weights`` = [whitening 1 x 1 x K*D x OUT, bias]; the mean image
``net.meta.normalization.averageImage[0, 0]`` (RGB, 0-255). Sizes are read from the file, so a
small file of the same layout builds a small network.
"""
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from scipy.io import loadmat
from torch import nn

# torchvision's VGG16 "D" configuration: conv widths, "M" = 2x2 max-pool
VGG16 = [64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512]
MODELS = {"VGG16-NetVLAD-Pitts30K": "Pitts30K_struct.mat", "VGG16-NetVLAD-TokyoTM": "TokyoTM_struct.mat"}
URL = "https://cvg-data.inf.ethz.ch/hloc/netvlad/{}"
NETVLAD_LAYER, WHITENING_LAYER = 30, 33


def default_checkpoint(model_name):
    """Where hloc caches the checkpoint: <torch hub dir>/netvlad/<model_name>.mat."""
    return Path(torch.hub.get_dir()) / "netvlad" / f"{model_name}.mat"


class NetVLADLayer(nn.Module):
    def __init__(self, dim, num_clusters):
        super().__init__()
        self.score_proj = nn.Conv1d(dim, num_clusters, kernel_size=1, bias=False)
        self.centers = nn.Parameter(torch.zeros(num_clusters, dim))

    def forward(self, x):
        """x [B, D, N] -> intra-normalised VLAD, flattened D-major ([B, D*K], element d*K + k), L2."""
        scores = F.softmax(self.score_proj(x), dim=1)  # B x K x N
        diff = x.unsqueeze(2) - self.centers.t().unsqueeze(0).unsqueeze(-1)  # B x D x K x N
        desc = (scores.unsqueeze(1) * diff).sum(dim=-1)
        desc = F.normalize(desc, dim=1)
        return F.normalize(desc.reshape(desc.shape[0], -1), dim=1)


def vgg16_backbone(widths):
    """VGG16 ``features`` up to conv5_3 (pre-activation): the 29 modules the checkpoint aligns with."""
    layers, cin, widths = [], 3, iter(widths)
    for item in VGG16:
        if item == "M":
            layers.append(nn.MaxPool2d(2, 2))
            continue
        cout = next(widths)
        layers += [nn.Conv2d(cin, cout, 3, padding=1), nn.ReLU(inplace=True)]
        cin = cout
    return nn.Sequential(*layers[:-1])


class NetVLAD(nn.Module):
    default_conf = {"model_name": "VGG16-NetVLAD-Pitts30K", "whiten": True, "weights": None}

    def __init__(self, conf=None):
        super().__init__()
        self.conf = conf = {**self.default_conf, **(conf or {})}
        if conf["model_name"] not in MODELS:
            raise ValueError(f"Unknown NetVLAD model '{conf['model_name']}'; available: {', '.join(MODELS)}.")
        path = Path(conf["weights"] or default_checkpoint(conf["model_name"]))
        if not path.is_file():
            raise FileNotFoundError(
                f"NetVLAD checkpoint {path} does not exist and nothing is downloaded here. Get "
                f"{URL.format(MODELS[conf['model_name']])} (hloc's source) and save it as {path} or pass its path "
                "as conf weights; or use the weight-free 'gradient_gem' global descriptor.")
        self._load(path)

    def _load(self, path):
        try:
            net = loadmat(path, struct_as_record=False, squeeze_me=True)["net"]
            layers = list(net.layers)
        except Exception as error:
            raise ValueError(f"{path} is not a MatConvNet NetVLAD checkpoint (net.layers): {error}") from error
        if len(layers) <= WHITENING_LAYER:
            raise ValueError(f"{path}: net.layers has {len(layers)} layers, expected at least {WHITENING_LAYER + 1}.")
        convs = [i for i, item in enumerate(_layout()) if item == "conv"]
        weights = []
        for i in convs:
            w = getattr(layers[i], "weights", None)
            if w is None or len(w) != 2 or np.ndim(w[0]) != 4:
                raise ValueError(f"{path}: layer {i} should be a conv layer with weights [W (SxSxINxOUT), b].")
            weights.append((np.asarray(w[0], np.float32), np.asarray(w[1], np.float32).reshape(-1)))
        self.backbone = vgg16_backbone([w.shape[3] for w, _ in weights])
        for index, (w, b) in zip(convs, weights):
            conv = self.backbone[index]
            if w.shape[2] != conv.in_channels:
                raise ValueError(f"{path}: conv layer {index} has {w.shape[2]} input channels, expected "
                                 f"{conv.in_channels}.")
            conv.weight.data = torch.from_numpy(w).permute(3, 2, 0, 1).contiguous()
            conv.bias.data = torch.from_numpy(b)
        assignment, centres = (np.asarray(a, np.float32) for a in layers[NETVLAD_LAYER].weights)
        dim, clusters = assignment.shape
        if dim != weights[-1][0].shape[3] or centres.shape != (dim, clusters):
            raise ValueError(f"{path}: NetVLAD layer {NETVLAD_LAYER} has assignment {assignment.shape} and centres "
                             f"{centres.shape}, expected D x K with D = {weights[-1][0].shape[3]}.")
        self.netvlad = NetVLADLayer(dim, clusters)
        self.netvlad.score_proj.weight.data = torch.from_numpy(assignment.T.copy()).unsqueeze(-1)
        self.netvlad.centers.data = torch.from_numpy(-centres.T.copy())
        self.whiten = None
        if self.conf["whiten"]:
            w, b = layers[WHITENING_LAYER].weights
            w = np.asarray(w, np.float32).reshape(-1, np.asarray(b).size)
            if w.shape[0] != dim * clusters:
                raise ValueError(f"{path}: whitening layer {WHITENING_LAYER} takes {w.shape[0]} inputs, "
                                 f"expected {dim * clusters}.")
            self.whiten = nn.Linear(w.shape[0], w.shape[1])
            self.whiten.weight.data = torch.from_numpy(w.T.copy())
            self.whiten.bias.data = torch.from_numpy(np.asarray(b, np.float32).reshape(-1))
        mean = np.asarray(net.meta.normalization.averageImage, np.float32)
        mean = mean[0, 0] if mean.ndim == 3 else mean.reshape(3)
        self.register_buffer("mean", torch.from_numpy(mean.copy()).view(1, 3, 1, 1))

    def forward(self, data):
        image = data["image"]
        if image.shape[1] != 3:
            raise ValueError(f"NetVLAD needs RGB images [B, 3, H, W], got {tuple(image.shape)}.")
        image = torch.clamp(image * 255, 0.0, 255.0) - self.mean
        descriptors = F.normalize(self.backbone(image).flatten(2), dim=1)
        desc = self.netvlad(descriptors)
        if self.whiten is not None:
            desc = F.normalize(self.whiten(desc), dim=1)
        return {"global_descriptor": desc}


def _layout():
    """Kind of each of the 29 backbone modules ("conv", "relu", "pool"), the .mat's layers 0..28."""
    kinds = []
    for item in VGG16:
        kinds += ["pool"] if item == "M" else ["conv", "relu"]
    return kinds[:-1]
