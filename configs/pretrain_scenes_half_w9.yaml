# configs/pretrain_scenes_half.yaml with a 9 x 9 fine window at 1/2 (variant mini_la_half_w9): the same 8 px reach
# as scenes_real's 5 x 5 window at 1/4, on a lattice twice as fine. Set after the 5 x 5 run read below scenes_real on
# all three validation sets and refined less accurately (README "A finer fine level"); the same rule, set before
# any score of this run: it becomes the default `scenes` only if its mean validation AUC@10 over the room, the
# planes and the bare hall beats scenes_real's by at least 1 point.
base: pretrain_scenes_half.yaml
output: outputs/pretrain_scenes_half_w9
model: {conf: scenes_half_w9}
