# Ablation (paper, supplement): supervising poses perturbed by a 1 degree rotation about a random axis.
base: ../euroc_matchformer_lite_pose.yaml
output: outputs/euroc_ablation_pose_noise_1deg
data:
  train:
    - {collection: datasets/euroc, pairs: pairs-train.txt, supervision: pose, pose_noise_deg: 1.0}
