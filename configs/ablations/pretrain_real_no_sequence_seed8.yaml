# A second seed of the control configs/ablations/pretrain_real_no_sequence.yaml (same start and settings).
base: pretrain_real_no_sequence.yaml
output: outputs/pretrain_scenes_real_no_sequence_seed8
seed: 8
