# configs/pretrain_scenes_real.yaml with one change: the planes' third of the samples is shared by scikit-image's
# photographs and twelve more, the `nature` wallpapers of Debian's package mate-backgrounds (GPL-2+: flowers, grass,
# leaves, sand, wood, water, sky; most are close-ups with a blurred background).
#   apt-get install mate-backgrounds
#   mkdir -p outputs/photos_mate_nature && cp /usr/share/backgrounds/mate/nature/*.jpg outputs/photos_mate_nature/
#   scenes-hloc finetune --config configs/ablations/pretrain_real_more_photos.yaml [--resume]
# Its control is configs/pretrain_scenes_real.yaml run on the same install (same start, steps, seed and sizes;
# renders of one install only). Rule, set before either run: the variant becomes `scenes` only if its mean
# validation AUC@10 over the room, the planes and the bare hall (benchmarks/bench_pretraining.py) beats both that
# control and the shipped `scenes_real` by at least 1; none of its photographs is in a validation set.
base: ../pretrain_scenes_real.yaml
output: outputs/pretrain_scenes_real_more_photos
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
      weight: 2.0
    - collection: outputs/photo_planes_mate_nature
      render: {config: photo_planes, overrides: {source: outputs/photos_mate_nature, licence: "GPL-2+ (Debian package mate-backgrounds)", views_per_photo: 12, image_size: [640, 480], focal: 500.0, val_photos: 0}}
      supervision: depth
      weight: 2.0
    - collection: outputs/visp_cube
      supervision: bootstrap
      bootstrap: supervision-train.h5
      weight: 4.0  # a third of the samples: rooms 4 x 1.0, planes 2.0 + 2.0
