"""The sine and cosine of one angle in one call, for compiled code.

The C library's ``sincos`` (glibc, musl) shares the argument reduction of ``sin`` and ``cos``
and costs about three quarters of the two calls; compiled code otherwise calls both.  glibc's
gives ``sin``'s and ``cos``'s numbers bit for bit (``tests/test_trig.py`` checks it on every
machine it runs on), so the trajectories and rewards do not change.  Where the C library has no
``sincos`` (macOS, Windows), :func:`sincos` calls ``sin`` and ``cos``.
"""

from __future__ import annotations

import math

import llvmlite.ir as ir
import numba
from numba.core import cgutils, types
from numba.extending import intrinsic


def _has_sincos() -> bool:
    import llvmlite.binding as llvm

    numba.njit(lambda x: math.sin(x))(0.0)  # numba's JIT now resolves the process's C symbols
    return bool(llvm.address_of_symbol("sincos"))


#: Whether compiled code calls the C library's ``sincos`` (else ``sin`` and ``cos``).
HAS_SINCOS = _has_sincos()


@intrinsic
def _libc_sincos(typingctx, x):  # type: ignore[no-untyped-def]
    if not isinstance(x, types.Float):
        return None
    sig = types.UniTuple(types.float64, 2)(types.float64)

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        dbl = ir.DoubleType()
        fnty = ir.FunctionType(ir.VoidType(), [dbl, dbl.as_pointer(), dbl.as_pointer()])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "sincos")
        s = cgutils.alloca_once(builder, dbl)
        c = cgutils.alloca_once(builder, dbl)
        arg = context.cast(builder, args[0], signature.args[0], types.float64)
        builder.call(fn, [arg, s, c])
        return context.make_tuple(builder, signature.return_type, [builder.load(s), builder.load(c)])

    return sig, codegen


if HAS_SINCOS:

    @numba.njit(cache=True, inline="always")
    def sincos(x: float) -> tuple[float, float]:
        """``(sin(x), cos(x))`` of ``x`` (rad), one C library call."""
        return _libc_sincos(x)

else:  # pragma: no cover - platforms without sincos

    @numba.njit(cache=True, inline="always")
    def sincos(x: float) -> tuple[float, float]:
        """``(sin(x), cos(x))`` of ``x`` (rad)."""
        return math.sin(x), math.cos(x)
