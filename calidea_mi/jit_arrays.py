"""NumPy arrays handed to Dr.Jit, in 64-byte aligned memory (the one owner of that upload).

Dr.Jit's LLVM backend maps a NumPy buffer in place instead of copying it, and the buffer's
alignment then matters twice (both measured):

* not 64-byte aligned (malloc's large blocks are only 16-byte aligned), every packet gather
  from it (``dr.gather`` of an ``ArrayXf`` or ``Vector4f``) silently becomes scalar gathers:
  106 of the 138 float gathers of the ``dimpled_multilayer`` kernel were these;
* the alignment is part of a kernel's key, so a kernel reading a fresh array recompiles
  whenever that array happens to be aligned differently (the forward engine's event kernel,
  ~0.2 s per chunk).
"""
from __future__ import annotations

import numpy as np

__all__ = ["aligned", "to_jit"]

ALIGNMENT_BYTES = 64


def aligned(values, dtype) -> np.ndarray:
    """A C-contiguous copy of ``values`` as ``dtype`` whose data start on a 64-byte boundary."""
    a = np.asarray(values)
    dtype = np.dtype(dtype)
    buf = np.empty(a.size * dtype.itemsize + ALIGNMENT_BYTES, dtype=np.uint8)
    offset = (-buf.ctypes.data) % ALIGNMENT_BYTES
    out = buf[offset:offset + a.size * dtype.itemsize].view(dtype).reshape(a.shape)
    out[...] = a
    return out


def to_jit(array_type, values, dtype=np.float32):
    """``values`` flattened into a Dr.Jit ``array_type`` (e.g. ``mi.Float``, ``UInt32``) from
    aligned memory."""
    return array_type(aligned(values, dtype).ravel())
