"""Four-lane half-precision loads, stores and bilinear blends for numba kernels (`background._fused_body`).

The background model is stored in IEEE binary16 (half the bytes of float32: at 512x512 with K = 3 the
two ping-pong buffers are 16 MB instead of 32 MB, which stays in the cache next to the rest of a
frame's work) and computed in float32.  numba has no float16 arrays on the CPU, so the model is a
uint16 array holding the half-precision bit patterns; these intrinsics load 4 halves as one 8-byte
vector and widen them to float32 (`vcvtph2ps` with F16C, `fcvtl` on AArch64), or narrow 4 float32
to halves (round to nearest even, exactly numpy's ``astype(np.float16)``) and store them.  Written as
scalars, moving a pixel's channels cost ~2.5x (numba would not vectorise them itself: its SLP pass is
off and a store to dst may alias the loads from src as far as LLVM knows).

The arithmetic lanes are ordinary IEEE float32 multiplies and adds in the scalar expression's order
(no fused multiply-add), so results are bit for bit those of the scalar code on the widened values
(tests/test_background.py holds `bilinear4h` to the scalar expression).  Offsets are element
offsets into a flat uint16 array; no bounds checks.

numba's on-disk cache of the kernels is keyed on a hash of `background.py`'s source, not this
file's: after editing an intrinsic here, delete ``onboard/core/__pycache__/background.*.nb[ic]``
so that the kernels recompile (touching `background.py` is not enough).
"""

from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.extending import intrinsic

_H4 = ir.VectorType(ir.HalfType(), 4)
_F4 = ir.VectorType(ir.FloatType(), 4)
_LANES = [ir.Constant(ir.IntType(32), c) for c in range(4)]


def _ptr(context, builder, array_type, array, offset, element):
    data = context.make_array(array_type)(context, builder, array).data
    return builder.bitcast(builder.gep(data, [offset]), element.as_pointer())


def _widen(context, builder, signature, args, offset):
    """<4 x float> of the 4 halves at element `offset` of the flat array args[0]."""
    ptr = _ptr(context, builder, signature.args[0], args[0], offset, _H4)
    return builder.fpext(builder.load(ptr, align=2), _F4)


def _as_tuple(context, builder, vector):
    ret = types.UniTuple(types.float32, 4)
    out = context.get_constant_undef(ret)
    for c in range(4):
        out = builder.insert_value(out, builder.extract_element(vector, _LANES[c]), c)
    return out


@intrinsic
def load1h(typingctx, flat, i):
    """flat[i] of a half-precision (uint16 bits) array as float32."""

    def codegen(context, builder, signature, args):
        ptr = _ptr(context, builder, signature.args[0], args[0], args[1], ir.HalfType())
        return builder.fpext(builder.load(ptr, align=2), ir.FloatType())

    return types.float32(flat, i), codegen


@intrinsic
def load4h(typingctx, flat, i):
    """flat[i:i + 4] of a half-precision (uint16 bits) array as a float32 4-tuple (one load)."""

    def codegen(context, builder, signature, args):
        return _as_tuple(context, builder, _widen(context, builder, signature, args, args[1]))

    return types.UniTuple(types.float32, 4)(flat, i), codegen


@intrinsic
def store4h(typingctx, flat, i, q0, q1, q2, q3):
    """flat[i:i + 4] = (q0, q1, q2, q3) as halves (each cast to float32 first, as an array store
    would, then rounded to nearest even); one store."""

    def codegen(context, builder, signature, args):
        v = ir.Constant(_F4, ir.Undefined)
        for c in range(4):
            q = context.cast(builder, args[2 + c], signature.args[2 + c], types.float32)
            v = builder.insert_element(v, q, _LANES[c])
        ptr = _ptr(context, builder, signature.args[0], args[0], args[1], _H4)
        builder.store(builder.fptrunc(v, _H4), ptr, align=2)
        return context.get_dummy_value()

    return types.void(flat, i, q0, q1, q2, q3), codegen


@intrinsic
def copy4h(typingctx, dst_flat, di, src_flat, si):
    """dst_flat[di:di + 4] = src_flat[si:si + 4] (one 8-byte load and store, no conversion)."""

    def codegen(context, builder, signature, args):
        word = ir.IntType(64)
        v = builder.load(_ptr(context, builder, signature.args[2], args[2], args[3], word), align=2)
        builder.store(v, _ptr(context, builder, signature.args[0], args[0], args[1], word), align=2)
        return context.get_dummy_value()

    return types.void(dst_flat, di, src_flat, si), codegen


@intrinsic
def bilinear4h(typingctx, flat, i00, i01, i10, i11, a00, a01, a10, a11):
    """Bilinear blend of 4 consecutive halves of `flat` at the element offsets i00..i11, in float32:
    ((a00·p00 + a01·p01) + a10·p10) + a11·p11 per lane -> UniTuple(float32, 4).

    Bit for bit `a00 * p00 + a01 * p01 + a10 * p10 + a11 * p11` in float32 on the widened taps,
    which `background._grid_gain` uses (tests/test_background.py holds the two equal).
    """

    def codegen(context, builder, signature, args):
        undef = ir.Constant(_F4, ir.Undefined)
        zeros = ir.Constant(ir.VectorType(ir.IntType(32), 4), [0] * 4)

        def tap(offset, weight):
            w = builder.shuffle_vector(builder.insert_element(undef, weight, _LANES[0]), undef, zeros)
            return builder.fmul(w, _widen(context, builder, signature, args, offset))

        acc = tap(args[1], args[5])
        for j in range(1, 4):
            acc = builder.fadd(acc, tap(args[1 + j], args[5 + j]))
        return _as_tuple(context, builder, acc)

    return types.UniTuple(types.float32, 4)(flat, i00, i01, i10, i11, a00, a01, a10, a11), codegen
