"""Unaligned 8-byte loads for numba kernels that compare or scan bytes a word at a time (the
deflate kernel's match lengths, the oracle's thin-class and boundary scans)."""

from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.extending import intrinsic


@intrinsic
def load8(typingctx, arr, idx):
    """The 8 bytes arr[idx:idx + 8] as one uint64 (an unaligned load; the caller keeps
    idx + 8 <= arr.size)."""
    sig = types.uint64(arr, idx)

    def codegen(context, builder, signature, args):
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        ptr = builder.gep(ary.data, [args[1]])
        return builder.load(builder.bitcast(ptr, ir.IntType(64).as_pointer()), align=1)

    return sig, codegen
