# The training run of the network shipped in the package (torchfluid/heightfield/weights/
# sfs_unet.pt, the default of `heightfield.stage: learned`): one CPU thread, 48 minutes on
# the development VM (docs/learned.md, docs/BENCHMARKS.md "The learned height-field stage"):
#
#   OMP_NUM_THREADS=1 nice -n 5 python -m torchfluid train configs/train/sfs_unet.yaml
#
# Everything else is the training config's default (`torchfluid.train.config`): the five training
# families, the held-out families and the four analytic scenes for validation, the randomized
# lights and cameras.
name: sfs_unet
seed: 0
threads: 1
model:
  widths: [12, 24, 48]
  light_width: 16
data:
  batch_size: 16
  views: 2
  sizes: [48, 64, 96]
optim:
  steps: 12000
  lr: 0.002
  warmup: 100
  # most steps learn the heights under the true light (what the shipped stage is measured on)
  estimated_light_share: 0.25
validation:
  every: 1000
output:
  checkpoint_every: 500
