# configs/pretrain_scenes_real.yaml with the image sequence distilled instead of SCENES' epipolar losses: the
# teacher's RANSAC inliers of each pair (the same supervision h5) are its correspondences, with the original losses
# (coarse NLL of their cells, fine L2 to their positions); same start, samples, steps and settings.
base: ../pretrain_scenes_real.yaml
output: outputs/pretrain_scenes_real_distill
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
    - collection: outputs/visp_cube
      supervision: distill
      bootstrap: supervision-train.h5
      weight: 4.0
