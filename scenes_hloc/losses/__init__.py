"""Training losses: SCENES' epipolar losses and the original correspondence losses."""
