"""The fused multiply-add of the compiled kernels.

:func:`fma` is LLVM's ``llvm.fma.f64``: a*b + c with ONE rounding (IEEE 754
fusedMultiplyAdd), one instruction on every x86-64 CPU since Haswell and on ARMv8, a
correctly rounded library call elsewhere -- so the same bits on every machine and in every
inlining context. Letting the compiler contract a*b + c where it sees fit
(``fastmath={'contract'}``) would not: its choice can differ between the offline loop and
the plant node's kernel (the same source inlined in different code), which would break the
offline-equals-lockstep guarantee.
"""

from __future__ import annotations

from numba.core import cgutils, types
from numba.extending import intrinsic

from . import kernel_cache  # noqa: F401 - numba's disk-cache guard, before the first kernel


@intrinsic
def fma(typingctx, a, b, c):
    """a*b + c rounded once (float64); callable from compiled code only."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        double = context.get_value_type(types.float64)
        fnty = cgutils.ir.FunctionType(double, [double] * 3)         # llvmlite's ir, through numba
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.fma.f64")
        return builder.call(fn, args)
    return sig, codegen


@intrinsic
def cold_path(typingctx):
    """Mark the block it is in as a rarely taken branch that the compiler must keep a branch:
    an empty ``asm sideeffect`` (no instruction is emitted), which LLVM can neither hoist nor
    speculate, so ``if rare: cold_path(); x = fix(x)`` is not turned into a select of
    ``fix(x)`` (min/max instructions on the dependency chain). The CPU then predicts the branch
    and runs on with the unfixed x: the test leaves the dependency chain. Use it only where the
    fixed value equals x bit for bit whenever the test is false."""
    sig = types.void()

    def codegen(context, builder, signature, args):
        fnty = cgutils.ir.FunctionType(cgutils.ir.VoidType(), [])
        builder.asm(fnty, "", "", [], True)
        return context.get_dummy_value()
    return sig, codegen


@intrinsic
def sqrt2(typingctx, a, b):
    """(sqrt(a), sqrt(b)) by ONE packed square root (``llvm.sqrt.v2f64``, vsqrtpd on x86-64):
    IEEE sqrt is correctly rounded lane by lane, so the same bits as two ``math.sqrt``; the
    divider unit, shared by square roots and divisions and not fully pipelined, does one
    operation instead of two."""
    sig = types.UniTuple(types.float64, 2)(types.float64, types.float64)

    def codegen(context, builder, signature, args):
        ir = cgutils.ir
        vec_t = ir.VectorType(ir.DoubleType(), 2)
        lane0 = ir.Constant(ir.IntType(32), 0)
        lane1 = ir.Constant(ir.IntType(32), 1)
        vec = builder.insert_element(ir.Constant(vec_t, ir.Undefined), args[0], lane0)
        vec = builder.insert_element(vec, args[1], lane1)
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(vec_t, [vec_t]), "llvm.sqrt.v2f64")
        root = builder.call(fn, [vec])
        return context.make_tuple(builder, signature.return_type,
                                  [builder.extract_element(root, lane0), builder.extract_element(root, lane1)])
    return sig, codegen


@intrinsic
def sincos(typingctx, x):
    """(sin(x), cos(x)) by ONE library call (``llvm.sincos.f64``: glibc's ``sincos``, which
    shares the argument reduction). glibc's sincos returns the bits of its sin and cos
    (checked on 785,715 arguments, the control loop's sample times among them, and by the
    record digests of ``bench/record_digest.py``). Written out because LLVM only merges a sin
    and a cos of one argument that sit in the same basic block: in the controller's step the
    cos was sunk into the branch of the derivative sources that use it, and stayed a second
    call."""
    sig = types.UniTuple(types.float64, 2)(types.float64)

    def codegen(context, builder, signature, args):
        ir = cgutils.ir
        double = ir.DoubleType()
        pair = ir.LiteralStructType([double, double])
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(pair, [double]), "llvm.sincos.f64")
        both = builder.call(fn, [args[0]])
        return context.make_tuple(builder, signature.return_type,
                                  [builder.extract_value(both, 0), builder.extract_value(both, 1)])
    return sig, codegen



@intrinsic
def sqrt4(typingctx, a, b, c, d):
    """(sqrt(a), sqrt(b), sqrt(c), sqrt(d)) by ONE packed square root (``llvm.sqrt.v4f64``:
    vsqrtpd on a 256-bit register with AVX, two 128-bit ones otherwise): correctly rounded
    lane by lane, the same bits as four ``math.sqrt``."""
    sig = types.UniTuple(types.float64, 4)(types.float64, types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        ir = cgutils.ir
        vec_t = ir.VectorType(ir.DoubleType(), 4)
        lanes = [ir.Constant(ir.IntType(32), i) for i in range(4)]
        vec = ir.Constant(vec_t, ir.Undefined)
        for lane, value in zip(lanes, args):
            vec = builder.insert_element(vec, value, lane)
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(vec_t, [vec_t]), "llvm.sqrt.v4f64")
        root = builder.call(fn, [vec])
        roots = [builder.extract_element(root, lane) for lane in lanes]
        return context.make_tuple(builder, signature.return_type, roots)
    return sig, codegen
