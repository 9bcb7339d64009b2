# A third pre-training stage of `scenes_base` for real photographs: the shipped base trained on its four rendered
# rooms and on photo planes (scikit-image's photographs, each a textured plane seen by random cameras: exact depth,
# real textures; README "Pre-training on photographs") at 640x480, with the original correspondence losses.
#   scenes-hloc finetune --config configs/pretrain_scenes_photo.yaml [--resume]
# renders the rooms and the planes if they are missing; validation: the planes of the two held-out photographs.
base: pretrain_scenes_base_640.yaml
output: outputs/pretrain_scenes_photo
model:
  weights: scenes_hloc/weights/scenes_base.pt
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
      weight: 4.0  # as many photo-plane samples as room samples
  eval:
    collection: outputs/photo_planes
    render: null
    pairs: pairs-val.txt
    max_pairs: 40
