# A second seed of configs/ablations/pretrain_real_photometric.yaml (same start and settings).
base: pretrain_real_photometric.yaml
output: outputs/pretrain_scenes_real_photometric_seed8
seed: 8
