"""Native CPU kernels behind XLA FFI custom calls (``build`` compiles and registers them).

- :func:`sssjax.kernels.conv3x3.conv3x3`: the U-Net's 3x3 convolution with its VJP, for XLA CPU.

``python -m sssjax.kernels`` builds the library into the cache and checks it against XLA.
"""
