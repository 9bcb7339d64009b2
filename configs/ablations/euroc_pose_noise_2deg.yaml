# Ablation (paper, supplement): supervising poses perturbed by a 2 degree rotation about a random axis.
base: ../euroc_matchformer_lite_pose.yaml
output: outputs/euroc_ablation_pose_noise_2deg
data:
  train:
    - {collection: datasets/euroc, pairs: pairs-train.txt, supervision: pose, pose_noise_deg: 2.0}
