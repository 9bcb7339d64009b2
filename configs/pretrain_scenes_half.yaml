# A finer network for real photographs: `scenes_real` (MatchFormer mini-LA) with a convolutional fine level at 1/2
# (variant mini_la_half, conf scenes_half), so that its matches refine on a lattice twice as fine as the 1/4 one
# that held the base back (README "The shipped base model"). Everything `scenes_real` has is loaded and frozen, so
# its coarse matches stay as they are; only the new level and the fine head train, with the original depth losses
# on the rooms and the photo planes at 640x480 (half the samples each), 300 steps.
#   scenes-hloc finetune --config configs/pretrain_scenes_half.yaml [--resume]
# The rule, set before any score: it becomes the default `scenes` only if its mean validation AUC@10 over the room,
# the planes and the bare hall (benchmarks/bench_pretraining.py at the conf's threshold 0.2) beats scenes_real's
# by at least 1 point.
base: pretrain_scenes_photo.yaml
output: outputs/pretrain_scenes_half
model:
  conf: scenes_half
  weights: scenes_hloc/weights/scenes_real.pt
loss:
  correspondence: {coarse_weight: 0.0}  # the coarse level is frozen: only the fine term trains
optim:
  lr: 3.0e-4  # the new layers start from scratch (the parent's pre-training rate)
  train_only: [backbone.layer0, fine_preprocess]
schedule: {checkpoint_every: 50, log_every: 10, eval_every: 300}
