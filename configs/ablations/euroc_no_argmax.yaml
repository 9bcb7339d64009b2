# Ablation (paper, Tables 3 and 6): the whole epipolar line as target (diverges in the paper).
base: ../euroc_matchformer_lite_pose.yaml
output: outputs/euroc_ablation_no_argmax
loss: {argmax: false}
