# The paper's own setting on the Quickstart scene: its near-overhead light (tilt 45, slant
# 0.81 deg), Tsai-Shah SFS and its guidance (vertical V_g = dz/dt at w_m = 0.015/h, no interior
# flow). At this light the image holds almost no signal linear in the heights, so the height field
# (and the fluid guided by it) is poor: docs/BENCHMARKS.md, "Failure cases".
extends: gentle_waves.yaml
light:
  tilt_deg: 45.0
  slant_deg: 0.81
heightfield:
  stage: tsai_shah
guidance:
  target_velocity: vertical
  w_a: 0.5          # x 1/h
  w_m: 0.015        # x 1/h
  w_flow: 0.0       # no interior flow guidance
  dt: 0.001         # the paper's guided step: Psi = 40 steps a frame at 25 fps
  initial_shape: flat  # a settled, flat fluid at frame 0
