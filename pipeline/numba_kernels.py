"""The numba kernels' switch and decorators, shared by geometry and the stages.

``RSS_NUMBA=0`` runs the numpy references instead of the kernels (a kernel gives its
reference's results bit for bit; tests compare them). Every kernel is compiled by ``jit``
(its helpers by ``jit_inline``): cache=True compiles once per machine, a ~0.1 s load per
process after that; error_model="numpy" drops the zero-division checks (IEEE division).
"""

from __future__ import annotations

import os

import numba
from numba import types
from numba.extending import intrinsic

KERNELS = os.environ.get("RSS_NUMBA", "1") != "0"     # numba kernels (else the numpy reference)
jit = numba.njit(cache=True, nogil=True, error_model="numpy")
jit_inline = numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")


def use_kernels(kernel: bool | None) -> bool:
    """Whether to run the numba kernels: the argument if given, else RSS_NUMBA (default on)."""
    return KERNELS if kernel is None else bool(kernel)


@intrinsic
def fma(typingctx, a, b, c):
    """a * b + c (float64) rounded once, for kernels that must round as a BLAS with FMA does
    (LLVM's fma: the instruction where the CPU has it)."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        return builder.fma(*args)
    return sig, codegen


@jit_inline
def fma_dot3(a0, a1, a2, b0, b1, b2):
    """a . b over three terms rounded as x86-64 OpenBLAS/MKL dgemm kernels round a product
    entry: one FMA chain over k ascending, fma(a2, b2, fma(a1, b1, a0 b0)) (the kernels that
    must give numpy's matmul bits: geometry.transform_fast, sim.lidar_dirs)."""
    return fma(a2, b2, fma(a1, b1, a0 * b0))
