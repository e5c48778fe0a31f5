"""Four-float vector loads, stores and bilinear blends for numba kernels (`background._fused_body`).

numba does not let LLVM vectorise a pixel's channels itself (its SLP pass is off by default, and a
store to dst may alias the loads from src as far as LLVM knows); written as scalars, moving the 16
floats of a mixture pixel cost ~2.5x the memory traffic (measured 3.1 vs 1.2 ms at 512x512).  These
intrinsics emit one 16-byte load or store per group of 4 channels.  The arithmetic lanes are
ordinary IEEE float32 multiplies and adds in the scalar expression's order (no fused multiply-add),
so results are bit for bit those of the scalar code (tests/test_background.py holds `bilinear4` to
the scalar expression).  Offsets are element offsets into a flat float32 array; no bounds checks.
"""

from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.extending import intrinsic

_F4 = ir.VectorType(ir.FloatType(), 4)
_LANES = [ir.Constant(ir.IntType(32), c) for c in range(4)]


def _vec_ptr(context, builder, array_type, array, offset):
    data = context.make_array(array_type)(context, builder, array).data
    return builder.bitcast(builder.gep(data, [offset]), _F4.as_pointer())


@intrinsic
def load4(typingctx, flat, i):
    """flat[i:i + 4] of a float32 array as a 4-tuple (one vector load)."""
    ret = types.UniTuple(types.float32, 4)

    def codegen(context, builder, signature, args):
        v = builder.load(_vec_ptr(context, builder, signature.args[0], args[0], args[1]), align=4)
        out = context.get_constant_undef(ret)
        for c in range(4):
            out = builder.insert_value(out, builder.extract_element(v, _LANES[c]), c)
        return out

    return ret(flat, i), codegen


@intrinsic
def store4(typingctx, flat, i, q0, q1, q2, q3):
    """flat[i:i + 4] = (q0, q1, q2, q3) (one vector store), each cast to float32 as an array
    store would."""

    def codegen(context, builder, signature, args):
        v = ir.Constant(_F4, ir.Undefined)
        for c in range(4):
            q = context.cast(builder, args[2 + c], signature.args[2 + c], types.float32)
            v = builder.insert_element(v, q, _LANES[c])
        builder.store(v, _vec_ptr(context, builder, signature.args[0], args[0], args[1]), align=4)
        return context.get_dummy_value()

    return types.void(flat, i, q0, q1, q2, q3), codegen


@intrinsic
def copy4(typingctx, dst_flat, di, src_flat, si):
    """dst_flat[di:di + 4] = src_flat[si:si + 4] (one vector load and store)."""

    def codegen(context, builder, signature, args):
        v = builder.load(_vec_ptr(context, builder, signature.args[2], args[2], args[3]), align=4)
        builder.store(v, _vec_ptr(context, builder, signature.args[0], args[0], args[1]), align=4)
        return context.get_dummy_value()

    return types.void(dst_flat, di, src_flat, si), codegen


@intrinsic
def bilinear4(typingctx, flat, i00, i01, i10, i11, a00, a01, a10, a11):
    """Bilinear blend of 4 consecutive float32 of `flat` at the element offsets i00..i11:
    ((a00·p00 + a01·p01) + a10·p10) + a11·p11 per lane -> UniTuple(float32, 4).

    Bit for bit `a00 * p00 + a01 * p01 + a10 * p10 + a11 * p11` in float32, which `background._grid_gain`
    uses (tests/test_background.py holds the two equal).
    """
    ret = types.UniTuple(types.float32, 4)

    def codegen(context, builder, signature, args):
        undef = ir.Constant(_F4, ir.Undefined)
        zeros = ir.Constant(ir.VectorType(ir.IntType(32), 4), [0] * 4)

        def tap(offset, weight):
            w = builder.shuffle_vector(builder.insert_element(undef, weight, _LANES[0]), undef, zeros)
            ptr = _vec_ptr(context, builder, signature.args[0], args[0], offset)
            return builder.fmul(w, builder.load(ptr, align=4))

        acc = tap(args[1], args[5])
        for j in range(1, 4):
            acc = builder.fadd(acc, tap(args[1 + j], args[5 + j]))
        out = context.get_constant_undef(ret)
        for c in range(4):
            out = builder.insert_value(out, builder.extract_element(acc, _LANES[c]), c)
        return out

    return ret(flat, i00, i01, i10, i11, a00, a01, a10, a11), codegen
