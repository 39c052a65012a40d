"""Native CPU kernels behind XLA FFI custom calls, for U-Net training and the local refinement's
per-pixel solve on XLA CPU.

- :mod:`sssjax.kernels.ops`: differentiable, batch-shardable JAX ops over the kernels:
  ``conv3x3`` and ``conv3x3_cat`` (3x3 'SAME' conv, of one input or of a channel concatenation),
  ``dense`` / ``dense_dot_general`` (x @ w with the kernel gradient in C++), ``max_pool_2x2``,
  ``scale_shift_relu`` (GroupNorm's affine map + ReLU), ``upsample_2x_bilinear``; and
  ``packed_solve``, the gather form's per-pixel gains and Cholesky solve (:mod:`sssjax.gather`).
- :mod:`sssjax.kernels.build`: compiles ``cpu_kernels.cc`` once into a per-CPU cache and
  registers the FFI targets; ``SSSJAX_NATIVE_KERNELS=0`` turns everything off.

``python -m sssjax.kernels`` builds the library and checks it against XLA.
"""
