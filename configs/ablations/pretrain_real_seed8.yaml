# A second seed of configs/pretrain_scenes_real.yaml (its samples and their order; same start and settings).
base: ../pretrain_scenes_real.yaml
output: outputs/pretrain_scenes_real_seed8
seed: 8
