# SCENES on EuRoC-MAV, LoFTR (indoor ScanNet weights, indoor_ds.ckpt), pose supervision: the paper's EuRoC run
# (Table 1) applied to LoFTR, which the paper does not fine-tune. Settings as for MatchFormer-lite there (the
# original training settings, weight decay 0.01, lr 1e-4), batch 8 as for ASpanFormer (the same 256-wide
# coarse level). Prepare the collection first:  scenes-hloc prepare-euroc --root EUROC_ROOT --output datasets/euroc
seed: 66
output: outputs/euroc_loftr_indoor_pose
model:
  conf: loftr_indoor
  weights: weights/indoor_ds.ckpt
data:
  image_size: [640, 480]
  num_workers: 4
  train:
    - {collection: datasets/euroc, pairs: pairs-train.txt, supervision: pose}
  eval: {collection: datasets/euroc, pairs: pairs-test.txt, max_pairs: 200, epi_threshold: 5.0e-4}
loss:
  coarse_loss: bce
  fine_loss: linear
  lambda: 0.5
  theta: 1.4142135623730951
optim:
  lr: 1.0e-4
  weight_decay: 0.01
  batch_size: 8
  warmup_steps: 400
  warmup_start: 0.1
  grad_clip: 0.5
  steps: 20000
  precision: bf16
schedule: {checkpoint_every: 500, log_every: 20, eval_every: 2000}
