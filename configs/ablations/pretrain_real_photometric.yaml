# configs/pretrain_scenes_real.yaml with one change: photometric augmentation of every training input (gamma,
# contrast, brightness, blur, noise, each drawn per image with probability 0.5; scenes_hloc/data/photometric.py).
base: ../pretrain_scenes_real.yaml
output: outputs/pretrain_scenes_real_photometric
data:
  augment: {probability: 0.5}
