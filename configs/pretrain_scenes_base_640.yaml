# Second pre-training stage of `scenes_base`: the stage-1 network (configs/pretrain_scenes_base.yaml,
# trained at 320x240) trained on the same rooms upsampled to 640x480, nearer the size it runs at (conf
# scenes_base: long side 960): its 1/4-resolution fine lattice is then 2 px of the rendered images instead of 4.
#   scenes-hloc finetune --config configs/pretrain_scenes_base.yaml
#   scenes-hloc finetune --config configs/pretrain_scenes_base_640.yaml [--resume]
#   scenes-hloc export outputs/pretrain_scenes_base_640/model.pt scenes_hloc/weights/scenes_base.pt
base: pretrain_scenes_base.yaml
output: outputs/pretrain_scenes_base_640
model:
  weights: outputs/pretrain_scenes_base/model.pt
data:
  image_size: [640, 480]
optim:
  lr: 1.0e-4
  warmup_steps: 20
  steps: 300
schedule: {checkpoint_every: 50, log_every: 10, eval_every: 100}
