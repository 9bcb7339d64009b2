# SCENES on San Francisco Landmarks, MatchFormer-lite outdoor weights, bootstrapped F, with
# MegaDepth pairs (original correspondence losses) mixed into every batch (paper, Table 2):
# batch = 8 San Francisco + 8 MegaDepth pairs, lr 1e-4, weight decay 0.01, long side 640 padded to 640x640.
# MegaDepth goes in the common layout (images/, sparse/, depth/<name>.npy, pairs-train.txt).
# There is no official outdoor lite-LA checkpoint: the paper's outdoor MatchFormer-lite is the SEA one.
seed: 66
output: outputs/sf_matchformer_lite_bootstrap
model:
  conf: matchformer_lite_sea
  weights: weights/outdoor-lite-SEA.ckpt
data:
  image_size: null
  resize_max: 640
  num_workers: 4
  train:
    - {collection: datasets/san_francisco, pairs: pairs-train.txt, supervision: bootstrap,
       bootstrap: bootstrap-matchformer_lite_sea.h5, weight: 1.0}
    - {collection: datasets/megadepth, pairs: pairs-train.txt, supervision: depth, weight: 1.0}
  eval: {collection: datasets/san_francisco_test, pairs: pairs-test.txt, max_pairs: 200, epi_threshold: 1.0e-4}
loss: {coarse_loss: bce, fine_loss: linear, lambda: 0.5}
optim:
  lr: 1.0e-4
  weight_decay: 0.01
  batch_size: 16
  warmup_steps: 200
  grad_clip: 0.5
  steps: 20000
  precision: bf16
schedule: {checkpoint_every: 500, log_every: 20, eval_every: 2000}
