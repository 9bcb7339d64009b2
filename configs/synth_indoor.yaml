# 'Pre-training' domain: a furnished room filmed by a walking, hand-held camera.
# Clean images (no blur, little noise); photo set A, disjoint from synth_drone's set B.
# Keys not given here take the defaults in scenes_hloc/data/synthetic.py (DEFAULTS).
seed: 0
num_images: 200
image_size: [640, 480]
focal: 500.0
test_fraction: 0.25
overlap_range: [0.1, 0.7]
pairs_per_image: 5
scene:
  room_size: [8.0, 6.0, 3.0]
  num_boxes: 6
  box_size: [0.4, 1.4]
  box_height: [0.3, 1.2]
  num_pillars: 2
  photos: [astronaut, brick, camera, chelsea, coffee, coins, page, text]
  texels_per_metre: 256
  photo_span: 1.0
motion:
  step: 0.06
  height: [1.3, 1.7]
  inward_deg: 45
  yaw_sway_deg: 35
  pitch_deg: -12
  pitch_sway_deg: 10
  roll_deg: 3
  shake_m: 0.01
  shake_deg: 0.4
sensor:
  exposure: [0.9, 1.1]
  gamma: [1.0, 1.0]
  noise: 0.003
  vignetting: 0.0
  shutter: 0.0
