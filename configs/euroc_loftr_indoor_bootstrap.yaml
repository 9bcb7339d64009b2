# SCENES on EuRoC-MAV without poses, LoFTR: F bootstrapped from the base model's matches (paper, Table 5).
#   scenes-hloc bootstrap --conf loftr_indoor --weights weights/indoor_ds.ckpt \
#     --images datasets/euroc/images --pairs datasets/euroc/pairs-train.txt \
#     --output datasets/euroc/bootstrap-loftr_indoor.h5
base: euroc_loftr_indoor_pose.yaml
output: outputs/euroc_loftr_indoor_bootstrap
data:
  train:
    - {collection: datasets/euroc, pairs: pairs-train.txt, supervision: bootstrap,
       bootstrap: bootstrap-loftr_indoor.h5}
