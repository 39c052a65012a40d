# The virtual rig: the simulator stands in for projector and camera (hw/virtual.py), so
# `sssjax acquire` can be tried, tested and timed without hardware:
#
#   sssjax acquire --rig experiments/rigs/virtual.yaml --plan quick --out sessions/virtual-quick
#
# The session equals `sssjax simulate --object soap --size smoke` frame for frame (same seed and
# plan), minus the ground truth in gt/. Every key is explained in example_rig.yaml.
name: virtual-smoke
projector:
  backend: virtual          # width/height come from virtual.size
camera:
  backend: virtual
virtual:
  object: soap              # soap, soap2, orange, leaf, marble, printed
  view: front               # front or back
  seed: 0
  size: smoke               # smoke (64x64, seconds), default (128x128), large (256x256)
  cfa: RGGB                 # raw RGGB mosaics; null for RGB frames
  noise: true
acquisition:
  retries: 2
  black_frames: 32
plan:
  # dot_spacing defaults to the simulated size's spacing (sssjax.jobs.simulate.SIZES)
  relight: [red_white, green_white, gradient]
