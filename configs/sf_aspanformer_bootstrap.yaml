# SCENES on San Francisco Landmarks, ASpanFormer outdoor (MegaDepth) weights, bootstrapped F, with MegaDepth
# pairs (original correspondence losses + flow loss on their ground truth) mixed into every batch (paper,
# Table 2): batch = 2 San Francisco + 2 MegaDepth pairs, 10 % of the coarse matches refined in training
# (30 % originally), LoFTR's sparse coarse loss, lr 1e-4, weight decay 0.01, long side 640 padded to 640x640.
#   scenes-hloc bootstrap --conf aspanformer_outdoor --weights weights/outdoor.ckpt \
#     --images datasets/san_francisco/images --pairs datasets/san_francisco/pairs-train.txt \
#     --output datasets/san_francisco/bootstrap-aspanformer_outdoor.h5
seed: 66
output: outputs/sf_aspanformer_bootstrap
model:
  conf: aspanformer_outdoor
  weights: weights/outdoor.ckpt
  train_coarse_percent: 0.1
data:
  image_size: null
  resize_max: 640
  num_workers: 4
  train:
    - {collection: datasets/san_francisco, pairs: pairs-train.txt, supervision: bootstrap,
       bootstrap: bootstrap-aspanformer_outdoor.h5, weight: 1.0}
    - {collection: datasets/megadepth, pairs: pairs-train.txt, supervision: depth, weight: 1.0}
  eval: {collection: datasets/san_francisco_test, pairs: pairs-test.txt, max_pairs: 200, epi_threshold: 1.0e-4}
loss: {coarse_loss: focal, fine_loss: linear, lambda: 0.5, correspondence: {coarse_loss: focal}}
optim:
  lr: 1.0e-4
  weight_decay: 0.01
  batch_size: 4
  warmup_steps: 200
  grad_clip: 0.5
  steps: 20000
  precision: bf16
schedule: {checkpoint_every: 500, log_every: 20, eval_every: 2000}
