# Control of configs/pretrain_scenes_real.yaml: the same 600 steps, settings and start without the image
# sequence (rooms and photo planes, half the samples each), so a change of the validation scores can be told
# apart from more training at 320x240 with BatchNorm frozen.
base: ../pretrain_scenes_real.yaml
output: outputs/pretrain_scenes_real_no_sequence
data:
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
