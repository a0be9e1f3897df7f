"""Taichi kernels of the model. Each has a NumPy twin in ``taichi_heaplets.reference``.

Fields have the shape (R, N, M): a leading replica axis, then the lattice.
Kernels take fields as templates; scalars that may change between calls are
ordinary arguments, so changing a parameter does not recompile.
"""
