# SCENES on EuRoC-MAV, ASpanFormer (indoor ScanNet weights), pose supervision (paper, Table 1).
# Prepare the collection first:  scenes-hloc prepare-euroc --root EUROC_ROOT --output datasets/euroc
# Paper: the original training settings, except weight decay 0.01, lr 1e-4 (as for MatchFormer) and batch 8.
# The coarse loss is LoFTR's sparse focal formulation (the paper's choice for ASpanFormer, made for
# computational reasons); the flow loss follows the pseudo ground truth (weight 0.1, applied twice as released). Paths are relative to the working directory.
seed: 66
output: outputs/euroc_aspanformer_pose
model:
  conf: aspanformer_indoor
  weights: weights/indoor.ckpt
data:
  image_size: [640, 480]
  num_workers: 4
  train:
    - {collection: datasets/euroc, pairs: pairs-train.txt, supervision: pose}
  eval: {collection: datasets/euroc, pairs: pairs-test.txt, max_pairs: 200, epi_threshold: 5.0e-4}
loss:
  coarse_loss: focal
  fine_loss: linear
  lambda: 0.5
  theta: 1.4142135623730951
  flow_weight: 0.1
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
