# Shared base of every case in configs/: each case says `extends: defaults.yaml` and only what
# differs. Values left out here take the dataclass defaults (`torchfluid config FILE` prints all).
seed: 0
device: auto
light:              # an oblique light: SFS has a linear signal to invert (the paper's near-
  tilt_deg: 45.0    # overhead tilt 45, slant 0.81 is in configs/gentle_waves_paper.yaml)
  slant_deg: 45.0
scene:
  extent: 1.0       # 1 m x 1 m patch
  resolution: 128   # pixels per side -> pixel size 7.8125 mm
  frames: 25        # 1 s at 25 fps
  fps: 25.0
  shading:
    albedo: 0.8
    ambient: 0.1
    specular: 0.0
    noise_std: 0.0
    quantize: true  # 8 bits, as a video file
heightfield:
  stage: pentland   # linear SFS in the Fourier domain; `tsai_shah` is the paper's method
  iterations: 5     # (Tsai-Shah's Jacobi iterations, when that stage is chosen)
two_scale:
  kernel_size: 9    # the paper's 9x9 Gaussian
  sigma: 2.0
fluid:              # the SPH block under the patch: no larger than the scene needs
  spacing: auto     # finest wavelength of the low-frequency field / points_per_wavelength
                    # (torchfluid.guidance.sizing)
  depth: auto       # half the longest wavelength (deep-water motion has decayed below)
  points_per_wavelength: 6.5
  rest_level: 0.0
sph:
  periodic: true    # open water: the patch repeats sideways
guidance:
  # The paper's Sec. 4 schedule and traction weight. V_g also carries the horizontal surface
  # velocity linear wave theory pairs with dz/dt, relaxed at w_m = 0.5/h: closer to the truth
  # than the paper's vertical V_g at 0.015/h on every scene but slight_waves, and on the SPH tank
  # (docs/BENCHMARKS.md). The paper's guidance: configs/gentle_waves_paper.yaml.
  target_velocity: potential
  w_a: 0.5          # x 1/h
  w_m: 0.5          # x 1/h
  # Beyond the paper: every particle, not only the two layers under the targets, relaxes at
  # 40/s towards the linear potential flow that brings the fluid's surface onto the frame's
  # targets within the frame (torchfluid.guidance.flow; docs/BENCHMARKS.md). 0: off.
  w_flow: 40.0      # 1/s
  dt: 0.001         # s, Psi = 40 steps per frame at 25 fps
  settle_time: 0.25  # s: five drag time constants (settle_damping_time 0.05 s)
