# The hall with its textures nearly smoothed away (a photo patch spans 4 m in 16 texels) and dimmer: a
# validation domain where the base matches little, like a textureless collection.
base: synth_drone.yaml
scene: {texels_per_metre: 4, photo_span: 4.0, ambient: 0.35}
