# gentle_waves under the paper's own setting: near-overhead light (tilt 45, slant 0.81 deg),
# Tsai-Shah SFS and the paper's guidance. At this light the image holds almost no signal linear
# in the heights, so the height field (and the fluid guided by it) is poor: docs/BENCHMARKS.md.
extends: gentle_waves.yaml
light:
  tilt_deg: 45.0
  slant_deg: 0.81
heightfield:
  stage: tsai_shah
guidance:           # the paper's guidance: V_g = dz/dt only, w_m = 0.015/h
  target_velocity: vertical
  w_m: 0.015
  w_flow: 0.0       # no interior flow guidance
