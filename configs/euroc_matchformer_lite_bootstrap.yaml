# SCENES on EuRoC-MAV without poses: F bootstrapped from the base model's matches (paper, Table 5).
#   scenes-hloc bootstrap --conf matchformer_lite_la --weights weights/indoor-lite-LA.ckpt \
#     --images datasets/euroc/images --pairs datasets/euroc/pairs-train.txt \
#     --output datasets/euroc/bootstrap-matchformer_lite.h5
base: euroc_matchformer_lite_pose.yaml
output: outputs/euroc_matchformer_lite_bootstrap
data:
  train:
    - {collection: datasets/euroc, pairs: pairs-train.txt, supervision: bootstrap,
       bootstrap: bootstrap-matchformer_lite.h5}
