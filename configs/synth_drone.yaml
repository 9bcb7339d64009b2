# 'New domain': an industrial hall with crates and pillars, filmed by a fast drone that yaws,
# pitches and rolls; motion blur, low light, vignetting, sensor noise and a gamma curve.
# Photo set B, disjoint from synth_indoor's set A.
# Keys not given here take the defaults in scenes_hloc/data/synthetic.py (DEFAULTS).
seed: 0
num_images: 200
image_size: [640, 480]
focal: 400.0
test_fraction: 0.25
overlap_range: [0.1, 0.7]
pairs_per_image: 5
scene:
  room_size: [16.0, 12.0, 5.0]
  num_boxes: 10
  box_size: [0.6, 2.0]
  box_height: [0.5, 2.5]
  num_pillars: 6
  pillar_width: [0.4, 0.9]
  clearance: 1.0
  photos: [grass, gravel, immunohistochemistry, motorcycle, rocket]
  texels_per_metre: 192
  photo_span: 1.5
motion:
  step: 0.2
  wall_margin: 1.5
  height: [1.0, 4.0]
  height_period: 80
  inward_deg: 30
  yaw_sway_deg: 70
  pitch_deg: -20
  pitch_sway_deg: 20
  roll_deg: 20
  sway_period: 50
  shake_m: 0.02
  shake_deg: 0.6
  shake_period: 4
sensor:
  exposure: [0.45, 0.7]
  gamma: [1.2, 1.6]
  noise: 0.01
  shot_noise: 0.004
  vignetting: 0.35
  shutter: 0.15
