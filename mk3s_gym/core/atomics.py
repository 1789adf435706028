"""Atomic operations on int64 arrays, for compiled threads that share work.

numba has no atomics of its own; these intrinsics emit LLVM's.  Each takes a 1-D int64
array and an element index (integers): the threads of
:func:`mk3s_gym.core.kernel.run_batch` take their elements from one counter
(:func:`fetch_add`), and the two threads of :func:`mk3s_gym.core.kernel.run_element_pair`
publish their progress (:func:`atomic_store`, :func:`atomic_load`) and claim ready work
(:func:`claim_below`).
"""

from __future__ import annotations

import os
from typing import Any

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic
from numpy.typing import NDArray

IntArray = NDArray[np.int64]


def _int_vector_and_integers(arr: Any, *ints: Any) -> bool:
    """The typing rule of every intrinsic here: a 1-D int64 array, then integers."""
    vector = isinstance(arr, types.Array) and arr.ndim == 1 and arr.dtype == types.int64
    return vector and all(isinstance(x, types.Integer) for x in ints)


def _element(context: Any, builder: Any, signature: Any, args: Any) -> Any:
    """A pointer to ``args[0][args[1]]``."""
    aryty = signature.args[0]
    ary = context.make_array(aryty)(context, builder, args[0])
    i = context.cast(builder, args[1], signature.args[1], types.intp)
    return cgutils.get_item_pointer(context, builder, aryty, ary, [i])


def _int64(context: Any, builder: Any, signature: Any, args: Any, k: int) -> Any:
    return context.cast(builder, args[k], signature.args[k], types.int64)


@intrinsic
def fetch_add(typingctx, counter, index, value):  # type: ignore[no-untyped-def]
    """``counter[index] += value`` as one atomic read-modify-write (seq_cst); returns the old value."""
    if not _int_vector_and_integers(counter, index, value):
        return None

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        v = _int64(context, builder, signature, args, 2)
        return builder.atomic_rmw("add", _element(context, builder, signature, args), v, "seq_cst")

    return types.int64(counter, index, value), codegen


@intrinsic
def atomic_load(typingctx, arr, index):  # type: ignore[no-untyped-def]
    """``arr[index]`` read atomically (acquire): the writes another thread made before it stored
    that value (:func:`atomic_store`) are visible after it."""
    if not _int_vector_and_integers(arr, index):
        return None

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        return builder.load_atomic(_element(context, builder, signature, args), "acquire", 8)

    return types.int64(arr, index), codegen


@intrinsic
def atomic_store(typingctx, arr, index, value):  # type: ignore[no-untyped-def]
    """``arr[index] = value`` written atomically (release): see :func:`atomic_load`."""
    if not _int_vector_and_integers(arr, index, value):
        return None

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        v = _int64(context, builder, signature, args, 2)
        builder.store_atomic(v, _element(context, builder, signature, args), "release", 8)
        return context.get_dummy_value()

    return types.void(arr, index, value), codegen


@intrinsic
def compare_exchange(typingctx, arr, index, expected, value):  # type: ignore[no-untyped-def]
    """``arr[index] = value`` if it holds ``expected``, atomically (seq_cst); True if it did."""
    if not _int_vector_and_integers(arr, index, expected, value):
        return None

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        old = _int64(context, builder, signature, args, 2)
        new = _int64(context, builder, signature, args, 3)
        res = builder.cmpxchg(_element(context, builder, signature, args), old, new, "seq_cst", "seq_cst")
        return builder.extract_value(res, 1)

    return types.boolean(arr, index, expected, value), codegen


#: The C library's call that gives the processor to another runnable thread (None: none is called).
#: A spinning wait calls it (:func:`relax`), so that where more threads run than there are cores
#: (other processes' envs), the wait costs them little.
YIELD_SYMBOL = "sched_yield" if os.name == "posix" else None


@intrinsic
def relax(typingctx):  # type: ignore[no-untyped-def]
    """Yield the processor once (:data:`YIELD_SYMBOL`), from a spinning wait."""

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        if YIELD_SYMBOL is not None:
            fnty = ir.FunctionType(ir.IntType(32), [])
            builder.call(cgutils.get_or_insert_function(builder.module, fnty, YIELD_SYMBOL), [])
        return context.get_dummy_value()

    return types.void(), codegen


@numba.njit(cache=True)
def claim_below(counters: IntArray, slot: int, limit_slot: int) -> int:
    """Claim the next unit of ``counters[slot]`` if it is below ``counters[limit_slot]`` (work that
    is ready): the unit, or -1 if none is ready."""
    while True:
        j = atomic_load(counters, slot)
        if j >= atomic_load(counters, limit_slot):
            return -1
        if compare_exchange(counters, slot, j, j + 1):
            return j
