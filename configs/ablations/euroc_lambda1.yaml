# Ablation (paper, Tables 3 and 6): removes the coarse loss.
base: ../euroc_matchformer_lite_pose.yaml
output: outputs/euroc_ablation_lambda1
loss: {lambda: 1.0}
