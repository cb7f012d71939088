"""Compiled copies of Pinocchio's output buffers into the per-stage stacks.

A per-stage loop calls Pinocchio once per stage on one ``Data``; Pinocchio
writes its results (``tau``, ``dtau_dq``, ... or ``ddq``, ``ddq_dq``, ...) into
the buffers of that ``Data``, which the next call overwrites. Copying them into
the (N, ...) stacks with ``np.copyto`` costs one numpy call (~0.5 us) per array
and stage, whatever the size: at n_J = 8 four copies cost about half of what the
Pinocchio call itself costs.

Here the copy of every buffer of one stage (or of one chunk of stages, from the
diagonal blocks of a horizon model's outputs) is one compiled call that takes
only a table of addresses (:func:`copy_table`), so that its dispatch does not
unbox one array per buffer: about 0.2-0.3 us at nv <= 8, 1 us at nv = 32.

The table holds raw addresses: it is valid as long as the source ``Data`` and
the destination stacks are alive and not reallocated (Pinocchio writes into the
same buffers on every call; :func:`check_table` verifies it). The owners keep
references to both.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import njit, types
from numba.extending import intrinsic

#: columns of a copy table row: src address, dst address, rows, cols, then the strides
#: (in elements) src row, src col, dst row, dst col
_TABLE_COLS = 8


@intrinsic
def _f64_pointer(typingctx, address):
    """The integer ``address`` as a ``double *`` (for :func:`numba.carray`)."""
    if not isinstance(address, types.Integer):
        return None
    ptr = types.CPointer(types.float64)

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], context.get_value_type(ptr))

    return ptr(address), codegen


def copy_table(pairs) -> np.ndarray:
    """The table of ``(source, destination)`` pairs that :func:`gather` copies.

    Sources and destinations are 1-D or 2-D float64 arrays or views, any strides
    (e.g. Pinocchio's column-major ``M``, a diagonal block of a horizon model's
    matrix, or ``stack[i]``), the two of a pair of the same shape.
    """
    rows = []
    it = 8
    for src, dst in pairs:
        if src.dtype != np.float64 or dst.dtype != np.float64:
            raise TypeError("copy_table: float64 arrays only")
        if dst.shape != src.shape or src.ndim not in (1, 2):
            raise ValueError(f"copy_table: destination shape {dst.shape} != source shape {src.shape}")
        if not dst.flags.writeable:
            raise ValueError("copy_table: read-only destination")
        if src.ndim == 2:
            (n0, n1), (s0, s1), (d0, d1) = src.shape, src.strides, dst.strides
        else:
            n0, n1, s0, d0, s1, d1 = 1, src.shape[0], 0, 0, src.strides[0], dst.strides[0]
        if any(x % it or x < 0 for x in (s0, s1, d0, d1)):
            raise ValueError("copy_table: strides must be nonnegative multiples of 8 bytes")
        rows.append([src.ctypes.data, dst.ctypes.data, n0, n1, s0 // it, s1 // it, d0 // it, d1 // it])
    return np.array(rows, dtype=np.int64).reshape(-1, _TABLE_COLS)


def check_table(table: np.ndarray, sources) -> None:
    """Raise if a source buffer has moved since the table was made (same order as the pairs)."""
    for row, src in zip(table, sources):
        if int(row[0]) != src.ctypes.data:
            raise RuntimeError("a Pinocchio output buffer moved: the copy table is stale")


@njit(cache=True, nogil=True)
def gather(table):
    """dst_r = src_r for every row r of ``table`` (see :func:`copy_table`)."""
    for r in range(table.shape[0]):
        n0, n1, s0, s1, d0, d1 = table[r, 2], table[r, 3], table[r, 4], table[r, 5], table[r, 6], table[r, 7]
        src, dst = table[r, 0], table[r, 1]
        if s1 == 1 and d1 == 1 and s0 == n1 and d0 == n1:  # both dense row-major: one flat copy
            x = numba.carray(_f64_pointer(src), (n0 * n1,))
            y = numba.carray(_f64_pointer(dst), (n0 * n1,))
            for k in range(n0 * n1):
                y[k] = x[k]
        elif s1 == 1 and d1 == 1:
            # one unit-stride carray per row: LLVM sees nonnegative indices and vectorises the copy
            for a in range(n0):
                x = numba.carray(_f64_pointer(src + 8 * a * s0), (n1,))
                y = numba.carray(_f64_pointer(dst + 8 * a * d0), (n1,))
                for b in range(n1):
                    y[b] = x[b]
        elif s0 == 1 and d0 == 1:  # both column-major: one unit-stride carray per column
            for b in range(n1):
                x = numba.carray(_f64_pointer(src + 8 * b * s1), (n0,))
                y = numba.carray(_f64_pointer(dst + 8 * b * d1), (n0,))
                for a in range(n0):
                    y[a] = x[a]
        elif s0 == 1 and d1 == 1:  # column-major source (Pinocchio's M): read along its columns
            ys = numba.carray(_f64_pointer(dst), ((n0 - 1) * d0 + n1,))
            for b in range(n1):
                x = numba.carray(_f64_pointer(src + 8 * b * s1), (n0,))
                for a in range(n0):
                    ys[a * d0 + b] = x[a]
        else:
            xs = numba.carray(_f64_pointer(src), ((n0 - 1) * s0 + (n1 - 1) * s1 + 1,))
            ys = numba.carray(_f64_pointer(dst), ((n0 - 1) * d0 + (n1 - 1) * d1 + 1,))
            for a in range(n0):
                for b in range(n1):
                    ys[a * d0 + b * d1] = xs[a * s0 + b * s1]
