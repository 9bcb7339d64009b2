# Pre-training of the package's base model `scenes_base` from scratch on the synth_indoor domain
# with the original correspondence losses (depth + pose), MatchFormer mini-LA at 320x240.
#   scenes-hloc finetune --config configs/pretrain_scenes_base.yaml [--resume]
# renders the four training rooms and the validation room if they are missing, then trains.
# Stage 1 of 2: configs/pretrain_scenes_base_640.yaml continues from its outputs/pretrain_scenes_base/model.pt;
# the shipped scenes_hloc/weights/scenes_base.pt is stage 2's model.pt in float16
# (see that file).
seed: 7
output: outputs/pretrain_scenes_base
model:
  conf: scenes_base
  weights: null
  train_pad_num_gt_min: 100
data:
  image_size: [320, 240]
  num_workers: 1
  train:
    - collection: outputs/pretrain_scenes_base/data/indoor-1
      render: {config: configs/synth_indoor.yaml, overrides: {seed: 1, image_size: [320, 240], focal: 250.0, overlap_grid_step: 4}}
      supervision: depth
    - collection: outputs/pretrain_scenes_base/data/indoor-2
      render: {config: configs/synth_indoor.yaml, overrides: {seed: 2, image_size: [320, 240], focal: 250.0, overlap_grid_step: 4}}
      supervision: depth
    - collection: outputs/pretrain_scenes_base/data/indoor-3
      render: {config: configs/synth_indoor.yaml, overrides: {seed: 3, image_size: [320, 240], focal: 250.0, overlap_grid_step: 4}}
      supervision: depth
    - collection: outputs/pretrain_scenes_base/data/indoor-4
      render: {config: configs/synth_indoor.yaml, overrides: {seed: 4, image_size: [320, 240], focal: 250.0, overlap_grid_step: 4}}
      supervision: depth
  eval:
    collection: outputs/pretrain_scenes_base/data/indoor-val
    render: {config: configs/synth_indoor.yaml, overrides: {seed: 100, image_size: [320, 240], focal: 250.0, overlap_grid_step: 4}}
    pairs: pairs-test.txt
    max_pairs: 40
loss:
  correspondence: {coarse_loss: nll}
optim:
  lr: 3.0e-4
  weight_decay: 0.01
  batch_size: 2
  warmup_steps: 100
  warmup_start: 0.1
  decay: cosine
  grad_clip: 0.5
  steps: 2000
  precision: bf16
schedule: {checkpoint_every: 100, log_every: 10, eval_every: 300}
