# configs/pretrain_scenes_xfeat.yaml at the scale the network matches at: every input at 1024 x 768 (the conf's long
# side), each step on 320 x 320 windows of both images centred on one teacher match (data.crops), 2000 steps at the lr
# adapt moves the transformer with. The rule, set before the run (docs/pretrained_default.md, "Trained at the
# matching scale"): the step-2000 network becomes `scenes` if its mean validation AUC@10 is at least 1 above today's.
base: pretrain_scenes_xfeat.yaml
output: outputs/pretrain_scenes_xfeat_windows
data: {image_size: [1024, 768], crop: [320, 320]}
optim: {lr: 1.0e-3, steps: 2000}
schedule: {checkpoint_every: 250, log_every: 10, eval_every: 500}
