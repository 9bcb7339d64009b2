# Ablation (paper, Tables 3 and 6): a wider on-line band.
base: ../euroc_matchformer_lite_pose.yaml
output: outputs/euroc_ablation_theta3sqrt2
loss: {theta: 4.242640687119285}
