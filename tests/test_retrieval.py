"""Global descriptors (NetVLAD from a .mat of the Pitts30k layout, the weight-free default) and retrieval pairs."""
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy.io import savemat

from scenes_hloc import extract_global, pairs_from_retrieval
from scenes_hloc.io.h5 import write_h5
from scenes_hloc.io.pairs import parse_pairs
from scenes_hloc.retrieval.netvlad import NetVLAD, _layout

WIDTHS = [4, 4, 6, 6, 8, 8, 8, 8, 8, 8, 8, 8, 8]  # VGG16's 13 convs, shrunk
CLUSTERS, WHITENED = 4, 16


def cell(*items):
    array = np.empty(len(items), dtype=object)
    array[:] = items
    return array


def small_netvlad_mat(path, seed=0):
    """A MatConvNet struct with the layout of Pitts30K_struct.mat, small channel counts; returns its arrays."""
    rng = np.random.default_rng(seed)
    layers, cin, widths = np.empty(34, dtype=object), 3, iter(WIDTHS)
    for i, kind in enumerate(_layout() + ["relu"] * 5):
        if kind == "conv":
            cout = next(widths)
            layers[i] = {"type": "conv", "weights": cell(rng.normal(0, 0.3, (3, 3, cin, cout)).astype(np.float32),
                                                         rng.normal(0, 0.1, cout).astype(np.float32))}
            cin = cout
        else:
            layers[i] = {"type": kind}
    arrays = {"assignment": rng.normal(size=(cin, CLUSTERS)).astype(np.float32),
              "centres_negated": rng.normal(size=(cin, CLUSTERS)).astype(np.float32),
              "whitening": rng.normal(size=(1, 1, cin * CLUSTERS, WHITENED)).astype(np.float32),
              "bias": rng.normal(size=WHITENED).astype(np.float32), "mean": np.array([120.0, 110.0, 100.0])}
    layers[30] = {"type": "netvlad", "weights": cell(arrays["assignment"], arrays["centres_negated"])}
    layers[33] = {"type": "whitening", "weights": cell(arrays["whitening"], arrays["bias"])}
    average = np.broadcast_to(arrays["mean"], (2, 2, 3)).astype(np.float32)
    savemat(path, {"net": {"layers": layers, "meta": {"normalization": {"averageImage": average}}}})
    return arrays


def test_netvlad_loads_the_mat_layout_and_matches_the_formula(tmp_path):
    arrays = small_netvlad_mat(tmp_path / "net.mat")
    model = NetVLAD({"weights": tmp_path / "net.mat"}).eval()
    assert len(model.backbone) == 29 and isinstance(model.backbone[28], torch.nn.Conv2d)
    image = torch.rand(1, 3, 48, 64)
    with torch.no_grad():
        desc = model({"image": image})["global_descriptor"]
        x = model.backbone(image * 255 - torch.tensor(arrays["mean"]).float().view(1, 3, 1, 1)).flatten(2)[0]
    # the formula, from the raw arrays: soft-assignment, residuals to the (negated) centres, intra-norm,
    # D-major flattening, L2, whitening, L2
    x = F.normalize(x, dim=0).numpy()
    a = torch.softmax(torch.from_numpy(arrays["assignment"].T @ x), 0).numpy()
    centres = -arrays["centres_negated"]
    vlad = np.stack([(a[k] * (x - centres[:, k:k + 1])).sum(1) for k in range(CLUSTERS)], 1)  # D x K
    vlad = vlad / np.linalg.norm(vlad, axis=0, keepdims=True)
    vlad = vlad.reshape(-1) / np.linalg.norm(vlad)
    expected = vlad @ arrays["whitening"].reshape(-1, WHITENED) + arrays["bias"]
    np.testing.assert_allclose(desc[0].numpy(), expected / np.linalg.norm(expected), atol=1e-4)


def test_netvlad_missing_checkpoint_says_what_to_do(tmp_path):
    with pytest.raises(FileNotFoundError, match="Pitts30K_struct.mat.*nothing is downloaded|nothing is downloaded"):
        NetVLAD({"weights": tmp_path / "absent.mat"})


def write_descriptors(path, descriptors):
    with write_h5(path, append=False) as hfile:
        for name, desc in descriptors.items():
            hfile.create_group(name).create_dataset("global_descriptor", data=np.asarray(desc, np.float16))


def test_pairs_topk_min_score_prefixes_self_and_too_many(tmp_path):
    unit = lambda v: np.asarray(v, float) / np.linalg.norm(v)  # noqa: E731
    write_descriptors(tmp_path / "global.h5", {
        "db/a.jpg": unit([1, 0, 0]), "db/b.jpg": unit([1, 0.5, 0]), "db/c.jpg": unit([0, 1, 0]),
        "query/q.jpg": unit([1, 0.1, 0]), "query/r.jpg": unit([-1, -0.2, 0.1])})
    out = tmp_path / "pairs.txt"
    pairs_from_retrieval.main(tmp_path / "global.h5", out, 2, query_prefix="query", db_prefix="db")
    assert parse_pairs(out) == [("query/q.jpg", "db/a.jpg"), ("query/q.jpg", "db/b.jpg")]
    # more neighbours than db images: all of them; r is opposite to all (negative cosines dropped, as hloc)
    pairs_from_retrieval.main(tmp_path / "global.h5", out, 10, query_prefix="query", db_prefix="db")
    assert [db for q, db in parse_pairs(out)] == ["db/a.jpg", "db/b.jpg", "db/c.jpg"]
    pairs_from_retrieval.main(tmp_path / "global.h5", out, 10, query_prefix="query", db_prefix="db", min_score=0.24)
    assert parse_pairs(out) == [("query/q.jpg", "db/a.jpg"), ("query/q.jpg", "db/b.jpg")]
    # db against itself: no self-pairs
    pairs_from_retrieval.main(tmp_path / "global.h5", out, 10, query_prefix=["db/"], db_list=["db/a.jpg", "db/c.jpg"])
    pairs = parse_pairs(out)
    assert all(a != b for a, b in pairs) and ("db/a.jpg", "db/c.jpg") in pairs and len(pairs) == 4
    with pytest.raises(ValueError, match="prefix"):
        pairs_from_retrieval.main(tmp_path / "global.h5", out, 1, query_prefix="night")


def test_weight_free_descriptor_retrieves_neighbouring_views(tmp_path, indoor_320):
    images = indoor_320 / "images"
    names = sorted(p.name for p in images.iterdir())[:12]  # the train trajectory
    path = extract_global.main(extract_global.confs["gradient_gem"], images, tmp_path, image_list=names,
                               num_workers=0)
    out = pairs_from_retrieval.main(path, tmp_path / "pairs.txt", 1)
    nearest = dict(parse_pairs(out))
    gaps = [abs(names.index(a) - names.index(b)) for a, b in nearest.items()]
    assert np.mean(np.array(gaps) <= 2) >= 0.75, nearest
