# SCENES on Aachen Day-Night v1.1 database images: bootstrapped F on NetVLAD pairs (cosine >= 0.24),
# an equal number of MegaDepth pairs in every batch (paper, supplement): same settings as San Francisco.
base: sf_matchformer_lite_bootstrap.yaml
output: outputs/aachen_matchformer_lite_bootstrap
data:
  train:
    - {collection: datasets/aachen_v1.1, pairs: pairs-db-netvlad.txt, supervision: bootstrap,
       bootstrap: bootstrap-matchformer_lite_sea.h5, weight: 1.0}
    - {collection: datasets/megadepth, pairs: pairs-train.txt, supervision: depth, weight: 1.0}
  eval: null
schedule: {eval_every: 0}
