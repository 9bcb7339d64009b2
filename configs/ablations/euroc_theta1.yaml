# Ablation (paper, Tables 3 and 6): a tighter on-line band.
base: ../euroc_matchformer_lite_pose.yaml
output: outputs/euroc_ablation_theta1
loss: {theta: 1.0}
