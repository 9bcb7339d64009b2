"""``adapt``: one command from a folder of images to an adapted matcher, its guard, control and report."""
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from scenes_hloc import evaluate, models
from scenes_hloc.cli import main as cli_main
from scenes_hloc.config import ConfigError
from scenes_hloc.io.pairs import parse_pairs, write_pairs
from scenes_hloc.io.supervision import read_supervision
from scenes_hloc.models.checkpoint import CheckpointError, read_checkpoint
from scenes_hloc.pipelines import adapt

pytestmark = pytest.mark.skipif(not Path(models.confs["scenes"]["model"]["weights"]).exists(),
                                reason="needs the shipped default model")

# 24 renders of 320x240: the teacher at half their size (a quarter of the matching time, the largest share of a
# run), small pair thresholds, two steps, 3 held-out pairs scored
SMALL = {"pairs": {"num_matched": 3, "sequential": 2}, "holdout": 0.25, "teacher": {"long_side": 160},
         "bootstrap": {"min_matches": 10, "min_inliers": 8},
         "train": {"steps": 2, "eval_every": 1, "long_side": 160, "crop": 96}, "guard": {"max_pairs": 3}}


def _images(collection, tmp_path):
    """The collection's images alone, as a user's folder: no poses, no depth."""
    folder = tmp_path / "photos"
    shutil.copytree(collection / "images", folder)
    return folder


def test_adapt_writes_a_usable_model_its_guard_control_and_report(indoor_320, tmp_path, fast_base):
    images, output = _images(indoor_320, tmp_path), tmp_path / "adapted"
    # two pairs among training images, one with a held-out image: the pose benchmark reports both apart
    held_out = set(adapt.split_names(sorted(p.name for p in images.iterdir()), SMALL["holdout"])[1])
    eval_pairs = ([pair for pair in parse_pairs(indoor_320 / "pairs-train.txt") if not held_out & set(pair)][:2]
                  + [pair for pair in parse_pairs(indoor_320 / "pairs-test.txt") if held_out & set(pair)][:1])
    posed = {"eval_model": indoor_320 / "sparse", "eval_pairs": write_pairs(tmp_path / "test-pairs.txt", eval_pairs)}
    iterative = {**SMALL, "rounds": 2}
    result = adapt.main(iterative, images, output, **posed)
    saved = json.loads((output / "adapted.json").read_text())
    assert saved["conf"] == "scenes" and saved["selected"] in ("adapted", "base")
    assert saved["supervision"] == "bootstrap" and saved["teacher"]["conf"] == "scenes"
    state, header = read_checkpoint(output / "model.pt")
    assert header["arch"] == models.confs["scenes"]["model"]["name"] and state
    assert set(result["rows"]) == {"base", "bn_only", "adapted"}
    for row in result["rows"].values():
        assert row["agreement"]["n_pairs"] == 3 and row["sfm"]["images"] <= 6 and "auc@10" in row["pose"]
        assert [subset["n_pairs"] for subset in row["pose"]["subsets"].values()] == [2, 1]
    # the guard scored the base (step 0) and every step; the run's best is what adapted.json points at
    records = [json.loads(line) for line in (output / "runs" / "adapted" / "log.jsonl").read_text().splitlines()]
    scored = {r["step"]: r["fit_uncertainty_px"] for r in records if r["kind"] == "eval"}
    assert list(scored) == [0, 1, 2] and saved["best_step"] == min(scored, key=scored.get)  # lower is better
    assert (saved["selected"] == "base") == (saved["best_step"] == 0)
    # the second round's F came from the student at step 1, and the report says so
    assert read_supervision(output / "runs" / "adapted" / "bootstrap-0-step000001.h5")
    report = (output / "report.md").read_text()
    assert "| bn_only |" in report and "| adapted |" in report and "AUC@10" in report
    held = result["rows"]["adapted"]["agreement"]  # both of the guard's candidate precision scores are shown
    assert f"| {held['median_error_px']:.3f} | {held['fit_uncertainty_px']:.4f} |" in report
    assert "pairs among training images (2) | AUC@10, pairs with a held-out image (1) |" in report
    assert "2 steps at 96x96 windows of the images at 160x128 in 2 rounds (F re-estimated by the student at step 1)" \
        in report
    assert (output / "matches_base.png").stat().st_size > 1000 and (output / "matches_adapted.png").exists()
    # the control moved BatchNorm statistics only
    bn, _ = read_checkpoint(output / "runs" / "bn_only" / "model.pt")
    base, _ = read_checkpoint(models.confs["scenes"]["model"]["weights"])
    assert all(torch.equal(bn[k].float(), base[k].float()) for k in base if k.endswith("weight"))
    assert any(not torch.equal(bn[k].float(), base[k].float()) for k in base if k.endswith("running_mean"))
    # the student trained what the base's architecture fine-tunes (recorded resolved), and nothing else
    fine_tuned = models.architecture(header["arch"]).ADAPT
    assert {k: json.loads((output / "adapt-config.json").read_text())["conf"]["train"][k]
            for k in ("lr", "train_only")} == fine_tuned
    student, _ = read_checkpoint(output / "runs" / "adapted" / "last.pt")
    moved = {k for k in base if k.endswith("weight") and not torch.equal(student[k].float(), base[k].float())}
    trains = fine_tuned["train_only"] or [""]
    assert moved and all(k.startswith(tuple(trains)) for k in moved)

    # rerunning the command resumes (here: finds everything done); another setting is refused, naming it
    written = (output / "model.pt").stat().st_mtime_ns
    pose_file = output / "report" / "base" / "pose.json"  # as folders from before the split by subset kept it
    pose_file.write_text(json.dumps({k: v for k, v in json.loads(pose_file.read_text()).items() if k != "pairs"}))
    recorded = output / "adapt-config.json"  # as folders from before train.loss recorded their conf
    older = json.loads(recorded.read_text())
    del older["conf"]["train"]["loss"]
    recorded.write_text(json.dumps(older))
    adapt.main(iterative, images, output, **posed)
    assert len(json.loads(pose_file.read_text())["pairs"]) == 3
    assert (output / "runs" / "adapted" / "best.pt").exists() and (output / "model.pt").stat().st_mtime_ns >= written
    recorded_lr = re.escape(repr(fine_tuned["lr"]))
    with pytest.raises(ConfigError, match=rf"adapt-config\.json.*train\.lr: {recorded_lr} -> 0\.0123"):
        adapt.main({**iterative, "train": {**SMALL["train"], "lr": 0.0123}}, images, output)
    # a folder from before guard.score was scored by inliers: the new default is a change, refused
    del older["conf"]["guard"]["score"]
    recorded.write_text(json.dumps(older))
    with pytest.raises(ConfigError, match=r"guard\.score: '<absent>' -> 'fit_uncertainty_px'"):
        adapt.main(iterative, images, output, **posed)


def test_a_student_that_never_beats_the_base_leaves_the_base(indoor_320, tmp_path, fast_base):
    """lr 0 with frozen BatchNorm: every checkpoint is the base, so none beats it and the output is the base."""
    images, output = _images(indoor_320, tmp_path), tmp_path / "unchanged"
    result = adapt.main({**SMALL, "train": {**SMALL["train"], "lr": 0.0}}, images, output)
    assert result["selected"] == "base" and result["best_step"] == 0
    assert "the output is the base" in (output / "report.md").read_text()
    state, _ = read_checkpoint(output / "model.pt")
    base, _ = read_checkpoint(models.confs["scenes"]["model"]["weights"])
    assert all(torch.equal(state[k].float(), base[k].float()) for k in base)


def test_bad_folders_fail_clearly_and_write_no_model(indoor_320, tmp_path, fast_base, capsys):
    few = tmp_path / "few"
    few.mkdir()
    for path in sorted((indoor_320 / "images").iterdir())[:3]:
        shutil.copy(path, few / path.name)
    with pytest.raises(ValueError, match=r"few holds 3 images; adapting needs at least 8"):
        adapt.main(SMALL, few, tmp_path / "out-few")
    shutil.copy(few / path.name, few / "IMG 0001 (copy).png")
    with pytest.raises(ValueError, match=r"few: 1 image names hold whitespace.*'IMG 0001 \(copy\)\.png'"):
        adapt.main(SMALL, few, tmp_path / "out-spaced")
    (few / "IMG 0001 (copy).png").unlink()
    (tmp_path / "tiff").mkdir()
    (tmp_path / "tiff" / "scan.tif").write_bytes(b"")
    with pytest.raises(ValueError, match=r"No images found in .*tiff \(looked for \.jpg, \.png"):
        adapt.main(SMALL, tmp_path / "tiff", tmp_path / "out-tiff")
    # a teacher that accepts no pair: the message says what was found, and nothing is half-written
    images, output = _images(indoor_320, tmp_path), tmp_path / "out-strict"
    strict = {**SMALL, "bootstrap": {"min_matches": 10 ** 6, "min_inliers": 8}}
    with pytest.raises(ValueError, match=r"teacher 'scenes' gave F for only 0 of the \d+ train pairs"):
        adapt.main(strict, images, output)
    assert not (output / "model.pt").exists() and not (output / "adapted.json").exists()
    # no retrieval pair above the floor and no sequential neighbours: said before any matching
    unrelated = {**SMALL, "pairs": {"num_matched": 3, "min_score": 0.9999, "sequential": 0}}
    with pytest.raises(ValueError, match=r"No train pairs among the \d+ train images of .*photos \(retrieval floor 0.9999\)"):
        adapt.main(unrelated, images, tmp_path / "out-unrelated")
    assert not (tmp_path / "out-unrelated" / "supervision-train.h5").exists()
    with pytest.raises(ValueError, match="eval_model and eval_pairs go together"):
        adapt.main(SMALL, images, tmp_path / "out-eval", eval_model=indoor_320 / "sparse")
    with pytest.raises(ConfigError, match=r"'guard\.score' must be one of \[.*'fit_uncertainty_px'\], got 'auc@10'"):
        adapt.main({**SMALL, "guard": {"score": "auc@10"}}, images, tmp_path / "out-score")
    with pytest.raises(ConfigError, match=r"'train\.train_only' must be 'architecture'.*prefixes, got 'backbone'"):
        adapt.main({**SMALL, "train": {**SMALL["train"], "train_only": "backbone"}}, images, tmp_path / "out-parts")
    with pytest.raises(ConfigError, match=r"'train\.positive_min_conf' must be .*1.*got 1\.5"):
        adapt.main({**SMALL, "train": {**SMALL["train"], "positive_min_conf": 1.5}}, images, tmp_path / "out-floor")
    # the command line: one line naming the problem, exit status 1
    assert cli_main(["adapt", "--images", str(few), "--output", str(tmp_path / "cli")]) == 1
    assert "holds 3 images" in capsys.readouterr().err


def test_a_finetune_runs_folder_is_refused_naming_what_adapt_does_not_write(indoor_320, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    for name in ("config.json", "last.pt", "model.pt"):
        (run / name).write_text("finetune's")
    with pytest.raises(FileExistsError, match=r"run holds what scenes-hloc adapt does not write "
                                              r"\(config\.json, last\.pt\)"):
        adapt.main(SMALL, indoor_320 / "images", run)
    assert (run / "model.pt").read_text() == "finetune's"
    assert sorted(path.name for path in run.iterdir()) == ["config.json", "last.pt", "model.pt"]


def test_a_wrong_base_checkpoint_is_refused_before_the_retrieval(indoor_320, tmp_path):
    torch.save({"layer.weight": torch.zeros(2, 2)}, tmp_path / "other.pt")
    output = tmp_path / "out"
    with pytest.raises(CheckpointError, match=r"other\.pt (does not match|is not \w+'s released)"):
        adapt.main({**SMALL, "base": {"conf": "scenes", "weights": str(tmp_path / "other.pt")}}, indoor_320 / "images",
                   output)
    assert not output.exists()


def test_a_refused_run_records_no_configuration_that_would_refuse_its_rerun(indoor_320, tmp_path):
    few = tmp_path / "few"
    few.mkdir()
    for path in sorted((indoor_320 / "images").iterdir())[:3]:
        shutil.copy(path, few / path.name)
    output = tmp_path / "out"
    for holdout in (0.25, 0.3):  # the rerun, with another setting, is refused for its images again
        with pytest.raises(ValueError, match=r"few holds 3 images; adapting needs at least 8"):
            adapt.main({**SMALL, "holdout": holdout}, few, output)
        assert not (output / "adapt-config.json").exists()


def test_bn_only_from_the_command_line(indoor_320, tmp_path, fast_base, capsys):
    """--bn-only: the control is the candidate; the output is it where it beats the base, else the base."""
    images, output = _images(indoor_320, tmp_path), tmp_path / "bn"
    code = cli_main(["adapt", "--images", str(images), "--output", str(output), "--bn-only", "--num-matched", "3",
                     "--sequential", "2", "--holdout", "0.25", "--min-matches", "10", "--min-inliers", "8",
                     "--teacher-long-side", "160", "--steps", "2", "--long-side", "160", "--crop", "96"])
    assert code == 0, capsys.readouterr().err
    saved = json.loads((output / "adapted.json").read_text())
    assert set(saved["rows"]) == {"base", "bn_only"} and saved["selected"] in ("bn_only", "base")
    score = adapt.confs["default"]["guard"]["score"]
    assert (saved["selected"] == "bn_only") == evaluate.better(score, saved["rows"]["bn_only"]["agreement"][score],
                                                               saved["rows"]["base"]["agreement"][score])
    assert "| bn_only |" in (output / "report.md").read_text() and not (output / "runs" / "adapted").exists()


def test_torchrun_shards_the_supervision_and_trains_two_ranks_in_sync(indoor_320, tmp_path):
    """Two CPU ranks: the teacher's F of every pair, each pair once (rank shards merged), DDP fine-tuning whose
    ranks hold the same weights at each checkpoint, and rank 0's outputs; then the same command in one
    process finds it all done."""
    images, output = _images(indoor_320, tmp_path), tmp_path / "ddp"
    launcher = tmp_path / "launch.py"  # the fast_base fixture's change, in every rank's process
    launcher.write_text(
        "import json, sys\nfrom scenes_hloc import models\nfrom scenes_hloc.pipelines import adapt\n"
        "models.confs['scenes']['model']['min_long_side'] = 320\n"
        "adapt.main(json.loads(sys.argv[1]), sys.argv[2], sys.argv[3])\n")
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29573",
               str(launcher), json.dumps(SMALL), str(images), str(output)]
    subprocess.run(command, check=True, env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=600)
    saved = json.loads((output / "adapted.json").read_text())
    assert saved["selected"] in ("adapted", "base") and (output / "model.pt").exists()
    train_pairs = parse_pairs(output / "pairs-train.txt")
    # every pair recorded once, accepted or rejected (rank shards merged), and enough of them accepted to train on
    recorded = read_supervision(output / "supervision-train.h5", accepted_only=False)
    assert {frozenset(p) for p in recorded} == {frozenset(p) for p in train_pairs} and len(recorded) > 4
    assert len(read_supervision(output / "supervision-train.h5")) > 4 and not list(output.glob("*.rank*"))
    checkpoints = [json.loads(line) for line in (output / "runs" / "adapted" / "log.jsonl").read_text().splitlines()]
    checkpoints = [r for r in checkpoints if r["kind"] == "checkpoint"]
    assert checkpoints and all(r["world_size"] == 2 and r["ranks_in_sync"] for r in checkpoints)
    written = (output / "model.pt").stat().st_mtime_ns
    subprocess.run([sys.executable, str(launcher), json.dumps(SMALL), str(images), str(output)], check=True,
                   timeout=600)
    assert (output / "model.pt").stat().st_mtime_ns >= written


def test_lr_scale_reaches_the_fine_tuning_not_the_control_and_bad_factors_are_refused(tmp_path):
    """train.lr_scale: its prefixes are the user's (parameter names), the fine-tuning's optimizer gets them, the
    BatchNorm-only control (no weight update) none; a negative factor or an empty prefix is refused naming it."""
    scaled = {"train": {"train_only": ["loftr_coarse.", "backbone.block5."], "lr_scale": {"backbone.": 0.03}}}
    conf = adapt.resolve(adapt.config_io.merge(adapt.confs["default"], scaled, open_keys=adapt.OPEN_KEYS), None, None)
    assert adapt.finetune_config(conf, tmp_path, tmp_path, [320, 256], "weights")["optim"]["lr_scale"] == \
        {"backbone.": 0.03}
    assert adapt.finetune_config(conf, tmp_path, tmp_path, [320, 256], "batchnorm")["optim"]["lr_scale"] == {}
    with pytest.raises(ConfigError, match=r"'train\.lr_scale\['backbone\.'\]' must be .*got -1"):
        adapt.check(adapt.config_io.merge(conf, {"train": {"lr_scale": {"backbone.": -1}}},
                                          open_keys=adapt.OPEN_KEYS))
    with pytest.raises(ConfigError, match=r"'train\.lr_scale' must map parameter-name prefixes to factors"):
        adapt.check(adapt.config_io.merge(conf, {"train": {"lr_scale": {"": 0.5}}}, open_keys=adapt.OPEN_KEYS))


def test_rounds_re_estimate_f_with_the_student_at_the_teachers_size(tmp_path):
    """--rounds R: the student re-estimates F R - 1 times, matching at the teacher's long side as the first round
    did, not at its conf's run size (960), which would make every later round's F another protocol's; refused
    with bn_only, which trains no student."""
    conf = adapt.resolve(adapt.config_io.merge(adapt.confs["default"], {"rounds": 3, "teacher": {"long_side": 480},
                                                                        "train": {"steps": 600}}), None, None)
    schedule = adapt.finetune_config(conf, tmp_path, tmp_path, [320, 256], "weights")["schedule"]
    assert schedule["bootstrap_every"] == 200 and schedule["bootstrap_long_side"] == 480
    single = adapt.resolve(adapt.config_io.merge(adapt.confs["default"], {}), None, None)
    assert "bootstrap_long_side" not in adapt.finetune_config(single, tmp_path, tmp_path, [320, 256], "weights")["schedule"]
    with pytest.raises(ConfigError, match=r"'rounds' > 1.*bn_only trains none"):
        adapt.check({**conf, "bn_only": True})


def test_distill_trains_on_the_teachers_matches_and_refuses_what_has_none(indoor_320, tmp_path):
    """train.loss 'distill': the fine-tuning (and its control) read the supervision h5 as the teacher's matches;
    refused before any work where there are none (F from poses, a sparse base) or where rounds would re-estimate F."""
    from scenes_hloc.models import get_conf
    from scenes_hloc.training import bootstrap, trainer
    output = tmp_path / "distilled"
    output.mkdir()
    write_pairs(output / "pairs-train.txt", parse_pairs(indoor_320 / "pairs-train.txt")[:4])
    bootstrap.main({"min_matches": 10, "min_inliers": 8, "ransac_threshold": 1.0}, get_conf("sift"),
                   indoor_320 / "images", output / "pairs-train.txt", output / "supervision-train.h5")
    conf = adapt.resolve(adapt.config_io.merge(adapt.confs["default"], {"train": {"loss": "distill", "crop": 96}}),
                         None, None)
    for update in ("weights", "batchnorm"):
        config = trainer.load_config(adapt.finetune_config(conf, output, indoor_320 / "images", [160, 128], update))
        (dataset,) = trainer.build_datasets(config)
        assert dataset.supervision == "distill" and dataset[0]["matches_valid"].sum() >= 8
    images = _images(indoor_320, tmp_path)
    with pytest.raises(ConfigError, match=r"'distill'.*COLMAP model .*sparse.*poses"):
        adapt.main({**SMALL, "train": {**SMALL["train"], "loss": "distill"}}, images, tmp_path / "a",
                   model=indoor_320 / "sparse")
    with pytest.raises(ConfigError, match=r"'distill'.*'aliked\+lightglue' is trained with its epipolar loss"):
        adapt.main({**SMALL, "base": {"conf": "aliked+lightglue"}, "train": {**SMALL["train"], "loss": "distill"}},
                   images, tmp_path / "b")
    with pytest.raises(ConfigError, match=r"'rounds' > 1.*'distill'"):
        adapt.main({**SMALL, "rounds": 2, "train": {**SMALL["train"], "loss": "distill"}}, images, tmp_path / "c")
    with pytest.raises(ConfigError, match=r"'train\.loss' must be one of \['distill', 'epipolar'\], got 'l2'"):
        adapt.main({**SMALL, "train": {**SMALL["train"], "loss": "l2"}}, images, tmp_path / "d")
    assert not any((tmp_path / name).exists() for name in "abcd")


def _budget_conf(**train):
    return adapt.resolve(adapt.config_io.merge(adapt.confs["default"], {"train": {"minutes": 20, **train}}), None,
                         None)


MEASURED = {"warmup_steps": 1, "timed_steps": 3, "image_size": [320, 240], "step_s": 4.0, "control_step_s": 1.0,
            "evaluation_s": 40.0, "evaluated_pairs": 8}  # 5 s per held-out pair
COUNTS = {"train_pairs": 60, "eval_pairs": 0}


def test_minutes_choose_the_steps_that_fit_from_the_measured_times():
    """--minutes N: per step a fine-tuning and a control step and the guard's share of an evaluation every
    eval_every steps; before them what was spent, the guard's start and the report (3 rows of SfM, the control's
    agreement, two pictures); 10 % in reserve; rounded down to eval_every; too little refused with the minimum."""
    conf = _budget_conf(eval_every=50)
    plan = adapt.budget_steps(conf, 180.0, MEASURED, COUNTS)
    per_step = 4.0 + 1.0 + 40.0 / 50
    report = 3 * (40.0 + adapt.MAPPING_S) + 40.0 + 2 * 5.0
    assert plan["allowance"]["report_s"] == pytest.approx(report) and plan["allowance"]["guard_start_s"] == 40.0
    assert plan["per_step_s"] == pytest.approx(per_step)
    assert plan["fits_steps"] == int((1200 - 180 - 40 - report) * 0.9 // per_step) == 118 and plan["steps"] == 100
    # the steps follow from the time: twice the budget, or half the step time, fits more; a slower step fewer
    assert adapt.budget_steps(_budget_conf(eval_every=50, minutes=40), 180.0, MEASURED, COUNTS)["steps"] == 300
    assert adapt.budget_steps(conf, 180.0, {**MEASURED, "step_s": 10.0}, COUNTS)["steps"] == 50
    # rounds re-estimate F of every training pair, the pose benchmark matches its pairs for each row: both counted
    three = adapt.budget_steps({**_budget_conf(eval_every=50, minutes=40), "rounds": 3}, 180.0, MEASURED, COUNTS)
    assert three["allowance"]["rounds_s"] == 2 * 60 * 5.0 and three["steps"] == 200
    posed = adapt.budget_steps(conf, 180.0, MEASURED, {**COUNTS, "eval_pairs": 4})
    assert posed["allowance"]["report_s"] == pytest.approx(report + 3 * 4 * 5.0)
    # --bn-only: the control's steps alone, no guard evaluation during them
    bn = adapt.budget_steps({**conf, "bn_only": True}, 180.0, {**MEASURED, "step_s": None}, COUNTS)
    assert bn["per_step_s"] == 1.0 and bn["allowance"]["guard_start_s"] == 0.0
    # too little: the message gives the fewest minutes, and those fit eval_every steps
    with pytest.raises(ValueError, match=r"--minutes 12\.6 is too little .* Give at least --minutes 12\.7 "
                                         r"\(rerun into the same output folder"):
        adapt.budget_steps(_budget_conf(eval_every=50, minutes=12.6), 180.0, MEASURED, COUNTS)
    assert adapt.budget_steps(_budget_conf(eval_every=50, minutes=12.7), 180.0, MEASURED, COUNTS)["steps"] == 50


def test_the_report_says_when_the_teacher_matches_better_than_the_output():
    conf = adapt.resolve(adapt.config_io.merge(adapt.confs["default"], {"teacher": {"conf": "sift"}}),
                         {"conf": "sift"}, None)
    assert adapt.separate_teacher(conf)
    assert not adapt.separate_teacher(adapt.resolve(adapt.config_io.merge(adapt.confs["default"], {}), None, None))

    def row(uncertainty, auc=None):
        return {"agreement": {"fit_uncertainty_px": uncertainty}, **({"pose": {"auc@10": auc}} if auc else {})}
    text = adapt.teacher_text(conf, {"adapted": row(0.5), "teacher": row(0.3)}, "adapted", "the teacher")
    assert text.startswith("**The teacher sift matches these images better than the adapted model** (the output: "
                           "adapted; held-out fit_uncertainty_px: the teacher 0.3, the output 0.5): use it (`--conf sift`)")
    assert "fitted to the teacher's own matches" in text
    # the pose benchmark, where both rows have it, decides: there the output is the better matcher
    text = adapt.teacher_text(conf, {"base": row(0.5, 40.0), "teacher": row(0.3, 30.0)}, "base", "the teacher")
    assert text.startswith("The output (base) matches these images at least as well as its teacher sift "
                           "(AUC@10: the teacher 30, the output 40)")
    bootstrapping = adapt.resolve(adapt.config_io.merge(adapt.confs["default"], {}), None, None)
    assert "the base row's" in adapt.teacher_text(bootstrapping, {"base": row(0.5)}, "base", "the teacher 'scenes'")


def test_minutes_time_real_steps_record_the_choice_and_a_rerun_keeps_it(indoor_320, tmp_path, fast_base,
                                                                         monkeypatch):
    """The timing runs real steps and a real guard evaluation; the seconds it found are then replaced by large
    ones (15000 s a step), so that the chosen steps do not depend on this machine's load: of --minutes 1000, after
    whatever the pairs and the supervision took, 2 steps fit (eval_every 2). With a teacher other than the base
    (sift), the report carries its row and its line. The steps train on windows (timed as they train), and a
    window larger than the images is refused before the folder records anything."""
    images, output = _images(indoor_320, tmp_path), tmp_path / "budget"
    real, calls = adapt.measure_costs, []

    def measure(*args, **kwargs):
        measured = real(*args, **kwargs)
        calls.append(measured)
        assert measured["step_s"] > 0 and measured["control_step_s"] > 0 and measured["evaluation_s"] > 0
        return {**measured, "step_s": 15000.0, "control_step_s": 3000.0, "evaluation_s": 1.0}

    monkeypatch.setattr(adapt, "measure_costs", measure)
    train = {k: v for k, v in SMALL["train"].items() if k != "steps"}
    budgeted = {**SMALL, "teacher": {"conf": "sift", "long_side": 320},
                "train": {**train, "eval_every": 2}}
    with pytest.raises(ConfigError, match=r"'train\.crop' 160 does not fit the images of .* at a long side of 160 "
                                          r"\(160x128\)"):
        adapt.main({**budgeted, "train": {**budgeted["train"], "crop": 160, "minutes": 100}}, images, output)
    assert not (output / "adapt-config.json").exists()
    with pytest.raises(ValueError, match=r"--minutes 100 is too little for these images: .* about 600\.0 min at "
                                         r"18000\.50 s per step .* Give at least --minutes 6\d\d(\.\d)? "):
        adapt.main({**budgeted, "train": {**budgeted["train"], "minutes": 100}}, images, output)
    assert not (output / "budget.json").exists() and not (output / "model.pt").exists()
    timed = [json.loads(line) for line in (output / "runs" / "timing-weights" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in timed if r["kind"] == "train"] == [1, 2, 3, 4]  # 1 warm-up, 3 timed

    # the budget raised in the same folder: not a changed setting while no steps were chosen
    result = adapt.main({**budgeted, "train": {**budgeted["train"], "minutes": 1000}}, images, output)
    plan = json.loads((output / "budget.json").read_text())
    assert len(calls) == 2 and plan["steps"] == result["steps"] == result["budget"]["steps"] == 2
    left = plan["budget_s"] - plan["spent_s"] - sum(v for k, v in plan["allowance"].items() if k != "reserve_s")
    assert plan["fits_steps"] == int(left * (1 - adapt.RESERVE) // plan["per_step_s"]) and plan["spent_s"] > 0
    for run in ("adapted", "bn_only"):  # the same-steps control
        recorded = json.loads((output / "runs" / run / "config.json").read_text())
        assert recorded["optim"]["steps"] == 2 and recorded["data"]["crop"] == [96, 96]
    report = (output / "report.md").read_text()
    assert "Time budget: --minutes 1000 (60000 s) for the whole run." in report
    assert "15000.00 s per fine-tuning step, 3000.00 s per control step" in report
    assert "**2 steps chosen** (a multiple of the guard's eval_every, 2)" in report
    assert "2 steps at 96x96 windows of the images at 160x128" in report
    # the teacher's row beside the others, and the line comparing it with the output
    assert set(result["rows"]) == {"base", "bn_only", "adapted", "teacher"}
    teacher = result["rows"]["teacher"]
    assert teacher["matcher"] == "sift" and teacher["agreement"]["n_pairs"] == 3 and teacher["sfm"] is None
    assert f"| teacher (sift) | {teacher['agreement']['agreement']:.1f} |" in report
    assert "matches these images better than the adapted model" in report or "at least as well as its teacher sift" \
        in report

    # a rerun reads the choice back: no timing, the same steps; a changed budget is now refused
    monkeypatch.setattr(adapt, "measure_costs", lambda *a, **k: pytest.fail("a rerun timed the steps again"))
    assert adapt.main({**budgeted, "train": {**budgeted["train"], "minutes": 1000}}, images, output)["steps"] == 2
    with pytest.raises(ConfigError, match=r"train\.minutes: 1000 -> 2000"):
        adapt.main({**budgeted, "train": {**budgeted["train"], "minutes": 2000}}, images, output)
    with pytest.raises(ConfigError, match=r"give train\.steps \(--steps\) or train\.minutes \(--minutes\)"):
        adapt.main({**budgeted, "train": {**budgeted["train"], "minutes": 1000, "steps": 4}}, images, output)


def test_training_defaults_to_windows_at_the_bases_matching_size_and_crop_0_is_the_whole_images(monkeypatch,
                                                                                                 tmp_path):
    conf = adapt.resolve(adapt.config_io.merge(adapt.confs["default"], {}), None, None)
    assert conf["train"]["long_side"] == models.confs["scenes"]["preprocessing"]["resize_max"]
    assert conf["train"]["crop"] == 320
    given = adapt.resolve(adapt.config_io.merge(adapt.confs["default"], {"train": {"long_side": 480}}), None, None)
    assert given["train"]["long_side"] == 480
    seen = []
    monkeypatch.setattr(adapt, "main", lambda conf, *args, **kwargs: seen.append(conf) or {"conf": "scenes",
                                                                                         "weights": "model.pt"})
    folders = ["--images", str(tmp_path), "--output", str(tmp_path / "adapted")]
    cli_main(["adapt", *folders, "--crop", "0", "--long-side", "320"])
    cli_main(["adapt", *folders, "--crop", "256"])
    cli_main(["adapt", *folders])
    assert [conf.get("train") for conf in seen] == [{"long_side": 320, "crop": None}, {"crop": 256}, None]
