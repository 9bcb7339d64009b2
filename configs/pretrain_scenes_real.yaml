# A fourth pre-training stage for real photographs: `scenes_photo` trained on real multi-view pairs that have no
# poses - the frames of ViSP's hand-held `cube` sequence, each pair's F from the shipped ALIKED+LightGlue's matches
# (teacher bootstrapping: SCENES' epipolar losses) - mixed with its rooms and photo planes (the original depth
# losses), a third of the samples each; the SCENES settings of `adapt` (320x240, BatchNorm frozen, lr 3e-5, BCE,
# lambda 0.5), three times its 200 steps as the sequence gets a third of the samples.
#   scenes-hloc prepare-image-sequence --source DIR/ViSP-images --output outputs/visp_cube
#   scenes-hloc finetune --config configs/pretrain_scenes_real.yaml [--resume]
# validation: agreement with the teacher's F on the pairs of the sequence's last 16 frames.
base: pretrain_scenes_photo.yaml
output: outputs/pretrain_scenes_real
model:
  weights: scenes_hloc/weights/scenes_photo.pt
data:
  image_size: [320, 240]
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
    - collection: outputs/photo_planes
      render: {config: photo_planes, overrides: {source: skimage, views_per_photo: 12, image_size: [640, 480], focal: 500.0}}
      supervision: depth
      weight: 4.0
    - collection: outputs/visp_cube
      supervision: bootstrap
      bootstrap: supervision-train.h5
      weight: 4.0  # a third of the samples: rooms 4 x 1.0, planes 4.0
  eval:
    collection: outputs/visp_cube
    render: null
    pairs: pairs-val.txt
    supervision: bootstrap
    bootstrap: supervision-val.h5
    max_pairs: 17
    threshold: 1.2  # adapt's guard: 2 px at a long side of 640, here 384
loss: {coarse_loss: bce, lambda: 0.5}
optim:
  lr: 3.0e-5
  warmup_steps: 20
  decay: constant
  steps: 600
  batchnorm: frozen
schedule: {checkpoint_every: 100, log_every: 10, eval_every: 200}
