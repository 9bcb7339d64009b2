# SCENES on EuRoC-MAV without poses, ASpanFormer: F bootstrapped from the base model's matches (paper, Table 5).
#   scenes-hloc bootstrap --conf aspanformer_indoor --weights weights/indoor.ckpt \
#     --images datasets/euroc/images --pairs datasets/euroc/pairs-train.txt \
#     --output datasets/euroc/bootstrap-aspanformer_indoor.h5
base: euroc_aspanformer_pose.yaml
output: outputs/euroc_aspanformer_bootstrap
data:
  train:
    - {collection: datasets/euroc, pairs: pairs-train.txt, supervision: bootstrap,
       bootstrap: bootstrap-aspanformer_indoor.h5}
