"""Fine-tuning: mixed supervision, checkpoints, exact resume, torchrun, and the loss options."""
import json
import os
import subprocess
import sys

import pytest
import torch

from scenes_hloc.config import ConfigError
from scenes_hloc.data.pairs_dataset import PairDataset
from scenes_hloc.io.pairs import parse_pairs, write_pairs
from scenes_hloc.io.supervision import read_inliers, read_supervision
from scenes_hloc.models import PACKAGED_WEIGHTS, get_conf, load_model
from scenes_hloc.models.checkpoint import read_checkpoint
from scenes_hloc.training import trainer


def _config(collection, output, steps=4, **overrides):
    conf = {"output": str(output), "model": {"train_pad_num_gt_min": 20},
            "data": {"image_size": [160, 128], "train": [
                {"collection": str(collection), "supervision": "pose", "weight": 1.0},
                {"collection": str(collection), "supervision": "depth", "weight": 1.0}]},
            "optim": {"steps": steps, "batch_size": 2}, "schedule": {"checkpoint_every": 2, "log_every": 1}}
    for section, values in overrides.items():
        conf.setdefault(section, {}).update(values)
    return conf


def _pose_batch(collection):
    """Two pose-supervised training pairs of the collection at 160x128, as the loader collates them."""
    dataset = PairDataset(collection / "images", parse_pairs(collection / "pairs-train.txt")[:2], "pose",
                          model=collection / "sparse", image_size=[160, 128])
    batch = torch.utils.data.default_collate([dataset[0], dataset[1]])
    for key in trainer.FLOAT64_KEYS:
        batch[key] = batch[key].float()
    return batch


def _log(output):
    return [json.loads(line) for line in (output / "log.jsonl").read_text().splitlines()]


def test_mixed_supervision_run_writes_checkpoints_logs_curves_and_evaluates(indoor_320, tmp_path):
    output = tmp_path / "run"
    conf = _config(indoor_320, output, data={"eval": {"collection": str(indoor_320), "max_pairs": 3}},
                   schedule={"eval_every": 4})
    final = trainer.main(conf)
    records = _log(output)
    train = [r for r in records if r["kind"] == "train"]
    assert [r["step"] for r in train] == [1, 2, 3, 4]
    assert any("coarse_epipolar" in r for r in train) and any("coarse_gt" in r for r in train)
    assert all(torch.isfinite(torch.tensor(r["loss"])) for r in train)
    assert [r["step"] for r in records if r["kind"] == "checkpoint"] == [2, 4]
    evaluation = [r for r in records if r["kind"] == "eval"]
    assert len(evaluation) == 1 and evaluation[0]["n_pairs"] == 3
    for name in ("curves-loss.png", "curves-eval.png", "last.pt", "model.pt", "config.json"):
        assert (output / name).exists(), name
    _, header = read_checkpoint(final)
    assert header["arch"] == "matchformer" and header["meta"]["step"] == 4 and "optimizer" not in header
    matcher = load_model(get_conf("matchformer_lite_la", weights=str(final))["model"], "cpu")
    assert matcher.checkpoint_header["meta"]["step"] == 4


def test_resume_continues_exactly_where_the_run_stopped(indoor_320, tmp_path):
    straight = trainer.main(_config(indoor_320, tmp_path / "straight", steps=4))
    interrupted = tmp_path / "interrupted"
    trainer.main(_config(indoor_320, interrupted, steps=2))  # as if it had crashed after step 2
    resumed = trainer.main(_config(indoor_320, interrupted, steps=4), resume=True)
    state_straight, _ = read_checkpoint(straight)
    state_resumed, _ = read_checkpoint(resumed)
    for key, value in state_straight.items():
        assert torch.equal(value, state_resumed[key]), key
    assert [r["step"] for r in _log(interrupted) if r["kind"] == "train"] == [1, 2, 3, 4]


def test_resume_refuses_a_changed_configuration(indoor_320, tmp_path):
    output = tmp_path / "run"
    trainer.main(_config(indoor_320, output, steps=2))
    with pytest.raises(ConfigError, match=r"config\.json \(the run being resumed\).*optim\.lr: 0\.0001 -> 0\.001"):
        trainer.main(_config(indoor_320, output, steps=4, optim={"lr": 1e-3}), resume=True)
    cosine = tmp_path / "cosine"
    trainer.main(_config(indoor_320, cosine, steps=2, optim={"decay": "cosine"}))
    with pytest.raises(ConfigError, match=r"optim\.steps: 2 -> 4"):  # the decay depends on the step count
        trainer.main(_config(indoor_320, cosine, steps=4, optim={"decay": "cosine"}), resume=True)


def test_evaluation_runs_at_its_own_interval(indoor_320, tmp_path):
    output = tmp_path / "run"
    trainer.main(_config(indoor_320, output, steps=4, data={"eval": {"collection": str(indoor_320), "max_pairs": 2}},
                         schedule={"eval_every": 3, "checkpoint_every": 2}))
    assert [r["step"] for r in _log(output) if r["kind"] == "eval"] == [3, 4]


def test_batchnorm_only_control_moves_statistics_not_weights(indoor_320, tmp_path):
    output = tmp_path / "bn"
    final = trainer.main(_config(indoor_320, output, steps=2, optim={"update": "batchnorm"}))
    torch.manual_seed(0)  # the trainer's seed: the same random init
    base = trainer.build_network(trainer.load_config(_config(indoor_320, "unused")))[0]
    adapted, _ = read_checkpoint(final)
    reference = base.state_dict()
    statistics = [k for k in reference if k.endswith(("running_mean", "running_var"))]
    assert statistics and any(not torch.equal(adapted[k], reference[k]) for k in statistics)
    parameters = {name for name, _ in base.named_parameters()}
    assert all(torch.equal(adapted[k], reference[k]) for k in parameters)
    train = [r for r in _log(output) if r["kind"] == "train"]
    assert len(train) == 2 and all("loss" not in r and "matches" in r for r in train)


def test_frozen_batchnorm_trains_weights_and_keeps_the_statistics(indoor_320, tmp_path):
    final = trainer.main(_config(indoor_320, tmp_path / "frozen", steps=2, optim={"batchnorm": "frozen"}))
    torch.manual_seed(0)
    reference = trainer.build_network(trainer.load_config(_config(indoor_320, "unused")))[0].state_dict()
    trained, _ = read_checkpoint(final)
    statistics = [k for k in reference if k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    assert statistics and all(torch.equal(trained[k], reference[k]) for k in statistics)
    assert any(not torch.equal(trained[k], reference[k]) for k in reference if k.endswith("weight"))


def test_train_only_trains_the_named_layers_and_keeps_the_rest_as_loaded(indoor_320, tmp_path):
    from scenes_hloc.models.checkpoint import save_checkpoint
    from scenes_hloc.models.matchformer import build_network
    torch.manual_seed(3)
    parent, _ = build_network("mini_la")
    save_checkpoint(tmp_path / "parent.pt", parent, "matchformer", "mini_la")
    depth_only = [{"collection": str(indoor_320), "supervision": "depth"}]
    conf = _config(indoor_320, tmp_path / "run", steps=2, data={"train": depth_only},
                   model={"conf": "scenes_half", "weights": str(tmp_path / "parent.pt")},
                   loss={"correspondence": {"coarse_weight": 0.0}},
                   optim={"train_only": ["backbone.layer0", "fine_preprocess"]})
    trained, header = read_checkpoint(trainer.main(conf))
    assert header["variant"] == "mini_la_half"
    reference = parent.state_dict()
    frozen = [k for k in reference if not k.startswith("fine_preprocess")]
    assert all(torch.equal(trained[k], reference[k]) for k in frozen)  # BatchNorm statistics included
    assert any(not torch.equal(trained[k], reference[k]) for k in reference if k.startswith("fine_preprocess"))
    added = [k for k in trained if k not in reference]
    assert added and all(k.startswith("backbone.layer0") for k in added)
    assert int(trained["backbone.layer0.1.num_batches_tracked"]) == 2  # the added level's statistics train
    assert all(r["coarse_gt"] == 0 for r in _log(tmp_path / "run") if r["kind"] == "train")

    conf["loss"]["correspondence"] = {}  # the log-space coarse loss on a frozen coarse level: no gradient to take
    with pytest.raises(ValueError, match="set loss.correspondence.coarse_weight to 0"):
        trainer.main({**conf, "output": str(tmp_path / "coarse")})
    conf["optim"]["train_only"] = ["backbone.layer9"]
    with pytest.raises(ConfigError, match=r"train_only: no parameter name starts with \['backbone\.layer9'\]"):
        trainer.main({**conf, "output": str(tmp_path / "other")})


def test_lr_scale_sets_each_prefix_its_share_of_the_lr(indoor_320, tmp_path):
    from scenes_hloc.models.checkpoint import save_checkpoint
    from scenes_hloc.models.matchformer import build_network
    torch.manual_seed(3)
    parent, _ = build_network("mini_la")
    save_checkpoint(tmp_path / "parent.pt", parent, "matchformer", "mini_la")
    optim = {**trainer.defaults["optim"], "lr": 1e-3, "lr_scale": {"backbone.": 0.1, "backbone.AttentionBlock1.": 0.0}}
    trained = trainer.restrict_training(parent, None)
    groups = trainer.learning_rate_groups(parent, trained, optim)
    lr_of = {id(p): group["lr"] for group in groups for p in group["params"]}
    names = dict(parent.named_parameters())
    assert sum(len(group["params"]) for group in groups) == len(trained)
    for name, parameter in names.items():  # the longest prefix decides
        expected = 0.0 if name.startswith("backbone.AttentionBlock1.") else 1e-4 if name.startswith("backbone.") else 1e-3
        assert lr_of[id(parameter)] == pytest.approx(expected), name

    depth_only = [{"collection": str(indoor_320), "supervision": "depth"}]
    conf = _config(indoor_320, tmp_path / "run", steps=2, data={"train": depth_only},
                   model={"conf": "scenes_base", "weights": str(tmp_path / "parent.pt")},
                   optim={"lr_scale": {"backbone.": 0.0}})
    state, _ = read_checkpoint(trainer.main(conf))
    backbone = [k for k in names if k.startswith("backbone.")]
    others = [k for k in names if not k.startswith("backbone.")]
    assert backbone and all(torch.equal(state[k], names[k]) for k in backbone)  # lr 0: not moved
    assert any(not torch.equal(state[k], names[k]) for k in others)
    conf["optim"].update(train_only=["fine_preprocess"], lr_scale={"backbone.": 0.1})
    with pytest.raises(ConfigError, match=r"lr_scale: no trained parameter's name starts with \['backbone\.'\]"):
        trainer.main({**conf, "output": str(tmp_path / "frozen")})
    conf["optim"].update(train_only=None, lr_scale={"backbone.": -1})
    with pytest.raises(ConfigError, match=r"optim\.lr_scale\['backbone\.'\]"):
        trainer.main({**conf, "output": str(tmp_path / "negative")})


def test_keep_best_scores_the_start_and_keeps_the_best_checkpoint(indoor_320, tmp_path):
    """Agreement with reference F's (here from the poses) at step 0 and at every evaluation; best.pt is the
    checkpoint of the best score (for an uncertainty, the lowest), the starting weights included."""
    from scenes_hloc.pipelines.adapt import pose_supervision
    reference = pose_supervision(indoor_320 / "sparse", indoor_320 / "pairs-test.txt", tmp_path / "reference.h5")
    output = tmp_path / "run"
    trainer.main(_config(indoor_320, output, steps=2, data={"eval": {
        "collection": str(indoor_320), "supervision": "bootstrap", "bootstrap": str(reference), "max_pairs": 2,
        "threshold": 2.0}}, schedule={"eval_every": 1, "keep_best": "fit_uncertainty_px"}))
    evals = {r["step"]: r["fit_uncertainty_px"] for r in _log(output) if r["kind"] == "eval"}
    assert sorted(evals) == [0, 1, 2]
    best_step, best_score = trainer.best_evaluation(output, "fit_uncertainty_px")
    assert best_score == min(evals.values()) and evals[best_step] == best_score
    assert read_checkpoint(output / "best.pt")[1]["meta"]["step"] == best_step
    with pytest.raises(ConfigError, match=r"'schedule\.keep_best' must be one of .*'inliers'.* got 'auc@10'"):
        trainer.load_config(_config(indoor_320, output, data={"eval": {
            "collection": str(indoor_320), "supervision": "bootstrap", "bootstrap": str(reference)}},
            schedule={"keep_best": "auc@10"}))


def test_depth_batch_without_ground_truth_cells_trains(indoor_320):
    """Depth samples with no valid correspondence (empty depth here) leave the ground-truth pads empty."""
    torch.manual_seed(0)
    network, _, _ = trainer.build_network(trainer.load_config(_config(indoor_320, "unused")))
    network.train()
    dataset = PairDataset(indoor_320 / "images", parse_pairs(indoor_320 / "pairs-train.txt")[:2], "depth",
                          model=indoor_320 / "sparse", depth_root=indoor_320, image_size=[160, 128])
    batch = torch.utils.data.default_collate([dataset[0], dataset[1]])
    for key in ("F", "K0", "K1", "T_0to1"):
        batch[key] = batch[key].float()
    batch["depth0"].zero_()
    batch["depth1"].zero_()
    loss, terms = trainer.training_loss(network, batch, trainer.defaults["loss"], torch.autocast("cpu", enabled=False))
    assert torch.isfinite(loss) and terms["coarse_gt"] == 0
    loss.backward()


def _torchrun(config_path, *args):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29571",
                    "-m", "scenes_hloc.cli", "finetune", "--config", str(config_path), *args],
                   check=True, env=env, timeout=300)


def test_torchrun_resume_is_exact_on_every_rank(indoor_320, tmp_path):
    """Two ranks whose draws differ (depth pairs pad with random ground truth): killed after step 2 and
    resumed, they end where an unbroken run ends only if each rank gets its own generator state back."""
    def config(output, steps):
        path = tmp_path / f"{output}-{steps}.json"
        path.write_text(json.dumps(_config(indoor_320, tmp_path / output, steps=steps, optim={"batch_size": 1})))
        return path
    _torchrun(config("straight", 4))
    _torchrun(config("interrupted", 2))
    _torchrun(config("interrupted", 4), "--resume")
    straight, _ = read_checkpoint(tmp_path / "straight" / "model.pt")
    resumed, header = read_checkpoint(tmp_path / "interrupted" / "model.pt")
    assert header["meta"]["step"] == 4
    for key, value in straight.items():
        assert torch.equal(value, resumed[key]), key
    _, last = read_checkpoint(tmp_path / "interrupted" / "last.pt")
    assert len(last["rng"]) == 2 and not torch.equal(last["rng"][0]["cpu"], last["rng"][1]["cpu"])


def test_torchrun_trains_two_cpu_ranks_in_sync(indoor_320, tmp_path):
    output = tmp_path / "ddp"
    config = tmp_path / "ddp.json"
    config.write_text(json.dumps(_config(indoor_320, output, steps=2, optim={"batch_size": 1})))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29571",
                    "-m", "scenes_hloc.cli", "finetune", "--config", str(config)], check=True, env=env, timeout=300)
    checkpoints = [r for r in _log(output) if r["kind"] == "checkpoint"]
    assert checkpoints and all(r["ranks_in_sync"] and r["world_size"] == 2 for r in checkpoints)
    assert (output / "model.pt").exists()


def _network_and_batch(collection):
    """(the base network in train mode, two pose-supervised pairs, no autocast): one loss evaluation's inputs."""
    torch.manual_seed(0)
    network, _, _ = trainer.build_network(trainer.load_config(_config(collection, "unused")))
    return network.train(), _pose_batch(collection), torch.autocast("cpu", enabled=False)


def test_loss_options_lambda_extremes_and_no_argmax(indoor_320):
    network, batch, no_autocast = _network_and_batch(indoor_320)
    base = {**trainer.defaults["loss"]}
    coarse_only, terms = trainer.training_loss(network, batch, {**base, "lambda": 0.0}, no_autocast)
    assert coarse_only.item() == pytest.approx(terms["coarse_epipolar"].item())
    fine_only, terms = trainer.training_loss(network, batch, {**base, "lambda": 1.0}, no_autocast)
    assert fine_only.item() == pytest.approx(terms["fine_epipolar"].item())
    whole_line, terms = trainer.training_loss(network, batch, {**base, "lambda": 0.0, "argmax": False}, no_autocast)
    assert whole_line.item() > coarse_only.item()  # many positives per row: a harder target
    whole_line.backward()
    assert all(torch.isfinite(p.grad).all() for p in network.parameters() if p.grad is not None)


def test_segment_and_band_train_with_pose_supervision(indoor_320):
    network, batch, no_autocast = _network_and_batch(indoor_320)
    base = {**trainer.defaults["loss"], "lambda": 0.0}
    plain, _ = trainer.training_loss(network, batch, base, no_autocast)
    narrowed, _ = trainer.training_loss(network, batch, {**base, "segment": True, "depth_range": [0.5, 20.0],
                                                         "band": "propagated", "pose_sigma_deg": [1.0, 1.0]},
                                        no_autocast)
    assert torch.isfinite(narrowed) and narrowed.item() != pytest.approx(plain.item())
    narrowed.backward()
    assert all(torch.isfinite(p.grad).all() for p in network.parameters() if p.grad is not None)
    with pytest.raises(ConfigError, match="depth_range"):
        trainer.load_config(_config(indoor_320, "unused", loss={"depth_range": [5.0, 1.0]}))


def test_segment_and_band_train_with_bootstrapped_supervision(indoor_320, tmp_path):
    """A bootstrapped F brings its uncertainty (from the stored inliers) and, with the collection's intrinsics, the
    pose recovered from it: close to the true relative pose, and both options train on it."""
    from scenes_hloc.data.pairs_dataset import recover_pose
    from scenes_hloc.geometry import fundamental_from_pose, rotation_error, translation_error
    from scenes_hloc.io.supervision import read_inliers, write_supervision
    from scenes_hloc.training import bootstrap
    supervision = bootstrap.main({"min_matches": 10, "min_inliers": 8, "ransac_threshold": 1.0}, get_conf("sift"),
                                 indoor_320 / "images", indoor_320 / "pairs-train.txt", tmp_path / "sift.h5")
    spec = {"collection": str(indoor_320), "supervision": "bootstrap", "bootstrap": str(supervision)}
    options = {"segment": True, "band": "propagated", "lambda": 0.0}
    conf = trainer.load_config(_config(indoor_320, "unused", loss=options, data={"train": [spec]}))
    dataset = trainer.build_datasets(conf)[0]
    poses = PairDataset(indoor_320 / "images", dataset.pairs, "pose", model=indoor_320 / "sparse",
                        image_size=[160, 128])
    inliers = read_inliers(supervision)
    well_supported = [i for i, pair in enumerate(dataset.pairs) if len(inliers[pair][0]) >= 100]
    assert len(well_supported) >= 3
    for index in well_supported:
        recovered, true = dataset[index], poses[index]
        assert rotation_error(true["R_supervision"], recovered["R_supervision"]) < 2.0
        # F alone is weak on the direction of t (up to 24° here), and cheirality keeps its sign
        assert translation_error(true["t_supervision"], recovered["t_supervision"]) < 45.0
        assert (true["t_supervision"] @ recovered["t_supervision"]) > 0
        assert torch.allclose(recovered["K0"], true["K0"]) and recovered["bootstrapped"]
        assert recovered["F_directions"].abs().sum() > 0 and not true["F_directions"].any()
        # the exact F gives the exact pose (cheirality picks the right one of four)
        F_true = fundamental_from_pose(*(poses[index][k] for k in ("K0", "K1", "R_supervision", "t_supervision")))
        R, t = recover_pose(F_true.numpy(), true["K0"].numpy(), true["K1"].numpy(),
                            *(k / true["scale0"].numpy() for k in inliers[dataset.pairs[index]]))
        assert rotation_error(true["R_supervision"], torch.from_numpy(R)) < 1e-3
        assert translation_error(true["t_supervision"], torch.from_numpy(t)) < 1e-3
    batch = torch.utils.data.default_collate([dataset[0], dataset[1]])
    for key in trainer.FLOAT64_KEYS:
        batch[key] = batch[key].float()
    torch.manual_seed(0)
    network = trainer.build_network(conf)[0].train()
    no_autocast = torch.autocast("cpu", enabled=False)
    plain, _ = trainer.training_loss(network, batch, {**conf["loss"], "segment": False, "band": "fixed"}, no_autocast)
    narrowed, _ = trainer.training_loss(network, batch, conf["loss"], no_autocast)
    assert torch.isfinite(narrowed) and narrowed.item() != pytest.approx(plain.item())
    # F stored without inliers has no uncertainty; the segment needs the collection's intrinsics
    bare = tmp_path / "bare.h5"
    write_supervision(bare, {pair: (F, 0, 0, True, None) for pair, F in read_supervision(supervision).items()})
    with pytest.raises(ConfigError, match=r"data\.train\[0\].*bare\.h5 stores none"):
        trainer.build_datasets(trainer.load_config(_config(indoor_320, "unused", loss={"band": "propagated"}, data={
            "train": [{**spec, "bootstrap": str(bare)}]})))
    with pytest.raises(ConfigError, match=r"data\.train\[0\].*intrinsics.*missing"):
        trainer.build_datasets(trainer.load_config(_config(indoor_320, "unused", loss={"segment": True}, data={
            "train": [{**spec, "model": "missing"}]})))


def test_config_errors_name_the_file_and_key(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text("optim:\n  lr: 1.0e-4\n  lerning_rate: 3\ndata:\n  train: [{collection: x}]\n")
    with pytest.raises(ConfigError, match=r"run\.yaml: unknown config key 'optim\.lerning_rate'"):
        trainer.load_config(path)
    path.write_text("data:\n  train: [{collection: x, supervison: pose}]\n")
    with pytest.raises(ConfigError, match=r"data\.train\[0\].*'supervison'"):
        trainer.load_config(path)
    path.write_text("loss: {lambda: 1.5}\ndata:\n  train: [{collection: x}]\n")
    with pytest.raises(ConfigError, match="lambda"):
        trainer.load_config(path)
    path.write_text("optim: {train_only: backbone}\ndata:\n  train: [{collection: x}]\n")
    with pytest.raises(ConfigError, match=r"'optim\.train_only' must be null or a list of parameter-name prefixes"):
        trainer.load_config(path)


def test_shipped_training_configs_load():
    from pathlib import Path
    configs = Path(__file__).resolve().parents[1] / "configs"
    training = [p for p in configs.rglob("*.yaml") if not p.name.startswith("synth")]
    assert len(training) >= 14
    assert trainer.load_config(configs / "pretrain_scenes_base.yaml")["data"]["train"][0]["supervision"] == "depth"
    for path in (p for p in training if not p.name.startswith("pretrain")):  # the paper's fine-tuning settings
        conf = trainer.load_config(path)
        assert conf["optim"]["lr"] == 1e-4 and conf["optim"]["weight_decay"] == 0.01, path
    loftr = trainer.load_config(configs / "euroc_loftr_indoor_bootstrap.yaml")
    assert loftr["model"]["conf"] == "loftr_indoor" and loftr["data"]["train"][0]["supervision"] == "bootstrap"
    ablation = trainer.load_config(configs / "ablations" / "euroc_theta1.yaml")
    assert ablation["loss"]["theta"] == 1.0 and ablation["data"]["train"][0]["supervision"] == "pose"


@pytest.mark.skipif(not (PACKAGED_WEIGHTS / "scenes_base.pt").exists(), reason="needs the shipped base model")
def test_iterative_bootstrapping_re_estimates_fundamentals_with_the_current_model(indoor_320, tmp_path, fast_base):
    from scenes_hloc.training import bootstrap
    base = str(PACKAGED_WEIGHTS / "scenes_base.pt")
    rules = {"min_matches": 10, "min_inliers": 8, "ransac_threshold": 1.0}
    pairs = write_pairs(tmp_path / "pairs.txt", parse_pairs(indoor_320 / "pairs-train.txt")[:6])  # matched 3 times
    first = bootstrap.main(rules, get_conf("scenes_base", weights=base), indoor_320 / "images", pairs,
                           tmp_path / "first.h5")
    output = tmp_path / "iterative"
    conf = _config(indoor_320, output, steps=4, model={"conf": "scenes_base", "weights": base},
                   schedule={"bootstrap_every": 2}, data={"train": [
                       {"collection": str(indoor_320), "supervision": "bootstrap", "pairs": str(pairs),
                        "bootstrap": str(first)}]})
    conf["bootstrap"] = rules
    trainer.main(conf)
    refreshed = output / "bootstrap-0-step000002.h5"
    assert refreshed.exists()
    assert len(read_supervision(refreshed, accepted_only=False)) == len(parse_pairs(pairs))
    # one checkpoint per step, the boundary's included (it used to be written again after the refresh)
    assert [r["step"] for r in _log(output) if r["kind"] == "checkpoint"] == [2, 4]
    # the round's file follows from the step: a run resumed after the boundary trains on it, unchanged
    written = refreshed.stat().st_mtime_ns
    conf["optim"]["steps"] = 6
    trainer.main(conf, resume=True)
    assert refreshed.stat().st_mtime_ns == written and (output / "bootstrap-0-step000004.h5").exists()


@pytest.mark.skipif(not (PACKAGED_WEIGHTS / "scenes_base.pt").exists(), reason="needs the shipped base model")
def test_iterative_bootstrapping_matches_at_the_schedules_long_side(indoor_320, tmp_path, fast_base):
    """schedule.bootstrap_long_side: the refreshed F come from the current model's matches at that size (adapt's
    teachers' size), not at its conf's run size (here 320, the renders' own)."""
    pairs = tmp_path / "pairs.txt"
    write_pairs(pairs, parse_pairs(indoor_320 / "pairs-train.txt")[:2])
    inliers = {}
    for long_side in (None, 160):
        conf = trainer.load_config(_config(indoor_320, tmp_path / str(long_side),
                                           model={"conf": "scenes_base"},
                                           schedule={"bootstrap_every": 2, "bootstrap_long_side": long_side},
                                           data={"train": [{"collection": str(indoor_320), "supervision": "bootstrap",
                                                            "pairs": str(pairs), "bootstrap": "unused.h5"}]}))
        conf["bootstrap"].update(min_matches=10, min_inliers=8, ransac_threshold=1.0)
        (refreshed,) = trainer.refresh_bootstrap(conf, PACKAGED_WEIGHTS / "scenes_base.pt", 2,
                                                 tmp_path / str(long_side)).values()
        inliers[long_side] = {pair: len(points) for pair, (points, _) in read_inliers(refreshed).items()}
    assert inliers[None].keys() == inliers[160].keys() and len(inliers[None]) == 2
    # a quarter of the pixels: a coarse grid of a quarter of the cells, so far fewer matches
    assert all(inliers[160][pair] < 0.6 * inliers[None][pair] for pair in inliers[None])
    with pytest.raises(ConfigError, match=r"schedule\.bootstrap_long_side"):
        trainer.load_config(_config(indoor_320, tmp_path / "bad", schedule={"bootstrap_long_side": 8}))


def test_aspanformer_fine_tunes_with_its_flow_loss(indoor_320, tmp_path):
    """ASpanFormer through the same loop: pose pairs (flow on the pseudo ground truth) mixed with depth pairs
    (flow on the ground truth); its checkpoint loads into the aspanformer conf."""
    output = tmp_path / "aspan"
    final = trainer.main(_config(indoor_320, output, steps=2, model={"conf": "aspanformer_indoor"},
                                 loss={"coarse_loss": "focal"}))
    train = [r for r in _log(output) if r["kind"] == "train"]
    assert len(train) == 2 and all(r["flow"] > 0 and torch.isfinite(torch.tensor(r["loss"])) for r in train)
    _, header = read_checkpoint(final)
    assert header["arch"] == "aspanformer" and header["variant"] == "indoor"
    matcher = load_model(get_conf("aspanformer_indoor", weights=str(final))["model"], "cpu")
    assert matcher.checkpoint_header["meta"]["step"] == 2


def test_aspanformer_flow_loss_follows_the_pseudo_ground_truth(indoor_320):
    torch.manual_seed(0)
    conf = trainer.load_config(_config(indoor_320, "unused", model={"conf": "aspanformer_indoor"}))
    network, arch, _ = trainer.build_network(conf)
    network.train()
    batch = _pose_batch(indoor_320)
    no_autocast = torch.autocast("cpu", enabled=False)
    loss, terms = trainer.training_loss(network, batch, conf["loss"], no_autocast)
    assert arch == "aspanformer" and terms["flow"] > 0 and "coarse_gt" not in terms
    loss.backward()
    decoder = network.loftr_coarse.layers[0].flow_decoder[0].weight
    assert decoder.grad is not None and decoder.grad.abs().sum() > 0
    flow = terms["flow"].item()
    without, terms = trainer.training_loss(network, batch, {**conf["loss"], "flow_weight": 0.0}, no_autocast)
    assert terms["flow"] == 0 and without.item() == pytest.approx(loss.item() - flow, rel=1e-4)


def test_loftr_fine_tunes_with_pose_and_bootstrap_supervision(indoor_320, tmp_path):
    """LoFTR through the same loop, from nothing but its contract: pose pairs and bootstrap pairs (F from a
    supervision file) mixed; the coarse transformer gets gradients, no architecture-specific term appears, and
    the checkpoint loads into the fine-tuned conf."""
    from scenes_hloc.pipelines.adapt import pose_supervision
    reference = pose_supervision(indoor_320 / "sparse", indoor_320 / "pairs-train.txt", tmp_path / "supervision.h5")
    output = tmp_path / "loftr"
    final = trainer.main(_config(indoor_320, output, steps=2, model={"conf": "loftr_outdoor"}, data={"train": [
        {"collection": str(indoor_320), "supervision": "pose", "weight": 1.0},
        {"collection": str(indoor_320), "supervision": "bootstrap", "bootstrap": str(reference), "weight": 1.0}]}))
    train = [r for r in _log(output) if r["kind"] == "train"]
    assert len(train) == 2 and all(r["coarse_epipolar"] > 0 and "flow" not in r for r in train)
    _, header = read_checkpoint(final)
    assert header["arch"] == "loftr" and header["variant"] == "outdoor"
    matcher = load_model(get_conf("scenes_loftr_outdoor", weights=str(final))["model"], "cpu")
    assert matcher.checkpoint_header["meta"]["step"] == 2

    conf = trainer.load_config(_config(indoor_320, "unused", model={"conf": "loftr_outdoor"}))
    network, arch, _ = trainer.build_network(conf)
    network.train()
    loss, terms = trainer.training_loss(network, _pose_batch(indoor_320), conf["loss"],
                                        torch.autocast("cpu", enabled=False))
    loss.backward()
    assert arch == "loftr" and set(terms) == {"coarse_epipolar", "fine_epipolar", "matches"}
    assert network.loftr_coarse.layers[0].q_proj.weight.grad.abs().sum() > 0


def test_input_size_that_does_not_fit_the_network_fails_before_training(indoor_320, tmp_path):
    conf = _config(indoor_320, tmp_path / "run", model={"conf": "aspanformer_indoor"},
                   data={"image_size": [160, 120]})
    with pytest.raises(ConfigError, match="160x120 does not fit model.conf 'aspanformer_indoor'.*multiples of 32"):
        trainer.main(conf)
