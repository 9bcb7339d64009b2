# Ablation (paper, Tables 3 and 6): removes the fine loss.
base: ../euroc_matchformer_lite_pose.yaml
output: outputs/euroc_ablation_lambda0
loss: {lambda: 0.0}
