# configs/pretrain_scenes_xfeat_windows.yaml with XFeat's last backbone blocks (block5, the fusion) training too, at
# 3 % of the transformer's lr (3e-5, the lr adapt fine-tunes whole networks at), their BatchNorm statistics kept.
# The rule, set before the run (docs/pretrained_default.md): default if 1 above today's `scenes` and above the frozen run.
base: pretrain_scenes_xfeat_windows.yaml
output: outputs/pretrain_scenes_xfeat_backbone
optim:
  batchnorm: frozen
  train_only: [loftr_coarse., coarse_matching., backbone.block5., backbone.block_fusion.]
  lr_scale: {backbone.: 0.03}
