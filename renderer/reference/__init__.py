"""Reference implementations: the plain numpy versions of stages the renderer runs as numba kernels.

They compute what the kernels compute, one vectorised step at a time, and are kept as the tests' oracles
(``tests/renderer/textures/test_texture_kernels.py``); nothing on a render's path uses them, but for
the fallback named in each module.
"""
