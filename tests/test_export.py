"""``scenes-hloc export``: a run's weights as shipped, and the average of several runs (a weight soup)."""
import pytest
import torch

from scenes_hloc import cli
from scenes_hloc.models import PACKAGED_WEIGHTS, get_conf, load_model
from scenes_hloc.models.checkpoint import CheckpointError, checkpoint_payload, read_checkpoint, write_checkpoint

SHIPPED = [PACKAGED_WEIGHTS / f"{name}.pt" for name in ("scenes_photo", "scenes_real")]  # one start, two stages


def _run(path, weight, counter=3, arch="matchformer", variant="mini_la", seed=0):
    payload = {**checkpoint_payload(torch.nn.Module(), arch, variant, meta={"step": 600, "seed": seed}),
               "optimizer": {"state": {}},
               "model": {"layer.weight": torch.full((2, 2), weight), "bn.num_batches_tracked": torch.tensor(counter)}}
    write_checkpoint(path, payload)
    return path


def test_one_run_is_stripped_and_halved(tmp_path):
    source = _run(tmp_path / "last.pt", 0.1)
    destination = tmp_path / "shipped.pt"
    cli.main(["export", str(source), str(destination)])
    state, header = read_checkpoint(destination)
    assert state["layer.weight"].dtype == torch.float16 and "optimizer" not in header
    assert header["meta"] == {"step": 600, "seed": 0}


def test_several_runs_are_averaged_with_their_shared_meta(tmp_path):
    sources = [_run(tmp_path / f"seed{seed}.pt", weight, seed=seed) for seed, weight in ((7, 1.0), (8, 2.0), (9, 6.0))]
    destination = tmp_path / "soup.pt"
    cli.main(["export", *map(str, sources), str(destination), "--float32"])
    state, header = read_checkpoint(destination)
    assert torch.equal(state["layer.weight"], torch.full((2, 2), 3.0))
    assert int(state["bn.num_batches_tracked"]) == 3
    assert header["meta"] == {"step": 600, "averaged": [str(s) for s in sources]}  # not one of the seeds


def test_averaging_refuses_runs_that_do_not_fit_together(tmp_path):
    first = _run(tmp_path / "a.pt", 1.0)
    other_variant = _run(tmp_path / "b.pt", 1.0, variant="lite_la")
    with pytest.raises(CheckpointError, match=r"b\.pt holds matchformer lite_la weights and .*a\.pt matchformer mini_la"):
        cli.main(["--debug", "export", str(first), str(other_variant), str(tmp_path / "out.pt")])
    other_counter = _run(tmp_path / "c.pt", 1.0, counter=4)
    with pytest.raises(CheckpointError, match=r"bn\.num_batches_tracked is 3 in .*a\.pt but differs in .*c\.pt"):
        cli.main(["--debug", "export", str(first), str(other_counter), str(tmp_path / "out.pt")])
    missing_key = tmp_path / "d.pt"
    payload = torch.load(first, weights_only=True)
    del payload["model"]["layer.weight"]
    write_checkpoint(missing_key, payload)
    with pytest.raises(CheckpointError, match=r"(?s)d\.pt does not match .*a\.pt.*missing keys \(1\): layer\.weight"):
        cli.main(["--debug", "export", str(first), str(missing_key), str(tmp_path / "out.pt")])
    assert not (tmp_path / "out.pt").exists()


def test_an_average_of_shipped_models_loads_as_their_conf(tmp_path):
    destination = tmp_path / "soup.pt"
    cli.main(["export", *map(str, SHIPPED), str(destination)])
    soup, _ = read_checkpoint(destination)
    photo, real = (read_checkpoint(path)[0] for path in SHIPPED)
    key = next(k for k in soup if k.endswith("weight") and not torch.equal(photo[k], real[k]))
    midpoint = (photo[key].float() + real[key].float()) / 2
    assert torch.allclose(soup[key].float(), midpoint, atol=1e-3)
    matcher = load_model(get_conf("scenes_photo", weights=str(destination))["model"], "cpu")
    assert matcher.checkpoint_header["meta"]["averaged"] == [str(path) for path in SHIPPED]
