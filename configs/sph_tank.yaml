# The SPH ground-truth experiment (the paper's Fig. 2 / Table 1): a settled tank shaken sideways
# for 0.25 s, then sloshing; its surface is rendered to video, the video alone is reconstructed
# from the same settled particle set, and Eq. 7 compares the particles frame by frame.
scene:
  kind: sph_tank
  extent: 0.6         # tank 0.6 m x 0.6 m
  resolution: 64
  frames: 20          # the paper's Table 1 lists 20 frames
  tank:
    shake_accel: 3.0  # m/s^2 along x
    shake_time: 0.25  # s
    spacing: 0.03     # m, the ground truth's particles (2400); Table 1 reconstructs at this one
light:
  tilt_deg: 0.0       # light from +x, the direction the tank sloshes in
  slant_deg: 45.0     # oblique light: SFS has a linear signal to invert
heightfield:
  stage: pentland
fluid:
  # spacing: auto (the default): from the video's finest wavelength. At the tank's 0.03 m the
  # reconstruction starts from the tank's own particles and Eq. 7 matches them by index; at any
  # other, Eq. 7 matches by material point (torchfluid.metrics.material_depth_rmse).
  depth: 0.18         # the tank's water depth: a walled tank holds what it holds
sph:
  periodic: false     # a walled tank
  # Index-matched particle paths are chaotic: rerun from initial particles jittered by 10 um, the
  # tank itself differs by 4.3 mm (Eq. 7 mean) at alpha 0.05 and 1.7 mm at 0.2 (`bench tank`,
  # "twin"). The more viscous tank keeps that floor well under the error being measured.
  viscosity: 0.2
guidance:
  # The tank is at rest when its video starts: its frame 0 is flat, and moving the fluid onto
  # frame 0's heights would put their error into the particles Eq. 7 follows (6.84 mm with
  # `frame` against 6.62 mm, docs/BENCHMARKS.md "The fluid's start").
  initial_shape: flat
