"""Pinocchio's storage read and written in place by compiled kernels.

A per-stage loop calls Pinocchio once per stage; Pinocchio writes its results
(``tau``, ``dtau_dq``, ..., ``oMi``) into the Eigen buffers of the ``Data``, which
keep their addresses from call to call. The compiled kernels of the stage layer,
the formulations and the solvers take these addresses (one integer per buffer)
rather than one numpy array per buffer and stage, so that their dispatch unboxes
nothing per stage:

* :func:`f64_pointer` / :func:`view_at`: an address as a ``double *`` or a 1-D array
  inside a kernel;
* :func:`copy_table` / :func:`gather`: the copy of every output buffer of one stage
  (or of one chunk of stages, from the diagonal blocks of a horizon model's outputs)
  into the (N, ...) stacks in one compiled call (a numpy copy costs ~0.5 us per
  array and stage, whatever its size);
* :func:`address_table`: the addresses of one ``Data`` per stage (RNEA's outputs,
  the joint placements ``oMi``, the ``fext`` vector), checked once for the layout
  the kernels read (:class:`LayoutError` otherwise);
* :func:`joint_forces`: the joint-local ``fext`` of world-aligned contact forces,
  written at those addresses.

Addresses are valid as long as their owners (the ``Data``, the fext vectors, the
stacks) are alive and not reallocated; the owners keep references to both, and
:func:`check_table` verifies that a source has not moved.
"""


from __future__ import annotations

import ctypes

import numba
import numpy as np
import pinocchio as pin
from numba import njit, types
from numba.extending import intrinsic

#: columns of a copy table row: src address, dst address, rows, cols, then the strides
#: (in elements) src row, src col, dst row, dst col
TABLE_COLS = 8


@intrinsic
def f64_pointer(typingctx, address):
    """The integer ``address`` as a ``double *`` (for :func:`numba.carray`)."""
    if not isinstance(address, types.Integer):
        return None
    ptr = types.CPointer(types.float64)

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], context.get_value_type(ptr))

    return ptr(address), codegen


@njit(cache=True, inline="always")
def view_at(address, n):
    """n float64 at an address, as a 1-D array (no copy)."""
    return numba.carray(f64_pointer(address), (n,))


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
    return np.array(rows, dtype=np.int64).reshape(-1, TABLE_COLS)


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
            x = numba.carray(f64_pointer(src), (n0 * n1,))
            y = numba.carray(f64_pointer(dst), (n0 * n1,))
            for k in range(n0 * n1):
                y[k] = x[k]
        elif s1 == 1 and d1 == 1:
            # one unit-stride carray per row: LLVM sees nonnegative indices and vectorises the copy
            for a in range(n0):
                x = numba.carray(f64_pointer(src + 8 * a * s0), (n1,))
                y = numba.carray(f64_pointer(dst + 8 * a * d0), (n1,))
                for b in range(n1):
                    y[b] = x[b]
        elif s0 == 1 and d0 == 1:  # both column-major: one unit-stride carray per column
            for b in range(n1):
                x = numba.carray(f64_pointer(src + 8 * b * s1), (n0,))
                y = numba.carray(f64_pointer(dst + 8 * b * d1), (n0,))
                for a in range(n0):
                    y[a] = x[a]
        elif s0 == 1 and d1 == 1:  # column-major source (Pinocchio's M): read along its columns
            ys = numba.carray(f64_pointer(dst), ((n0 - 1) * d0 + n1,))
            for b in range(n1):
                x = numba.carray(f64_pointer(src + 8 * b * s1), (n0,))
                for a in range(n0):
                    ys[a * d0 + b] = x[a]
        else:
            xs = numba.carray(f64_pointer(src), ((n0 - 1) * s0 + (n1 - 1) * s1 + 1,))
            ys = numba.carray(f64_pointer(dst), ((n0 - 1) * d0 + (n1 - 1) * d1 + 1,))
            for a in range(n0):
                for b in range(n1):
                    ys[a * d0 + b * d1] = xs[a * s0 + b * s1]


# ---------------------------------------------------------------------------------------- address tables
#: the Eigen buffers of one Data read by the kernels, in the order of the address table
BUFFERS = ("tau", "dtau_dq", "dtau_dv", "M", "J", "dJ", "dAdq", "dAdv")
#: the columns of an address table row: those buffers, then oMi and fext
TAU, DQ, DV, MASS, JAC, DJAC, DADQ, DADV, OMI, FEXT = range(10)



class LayoutError(RuntimeError):
    """Pinocchio's storage does not have the layout the kernels read (the caller falls back to numpy)."""


def stage_datas(model, N: int):
    """(datas, fexts): one ``Data`` and one zero fext vector per stage, for reading in place by
    :func:`address_table`'s addresses."""
    return [model.createData() for _ in range(N)], [zero_fext(model) for _ in range(N)]


def zero_fext(model):
    """A zero fext vector (one Force per joint), for writing at :func:`sixvector_base`'s address."""
    fx = pin.StdVec_Force()
    for _ in range(model.njoints):
        fx.append(pin.Force.Zero())
    return fx


def sixvector_base(items, nJ: int, what: str, writeable: bool = False) -> int:
    """The address of nJ Pinocchio Motions or Forces (``data.v``, ``data.a``, an fext vector) stored as one
    contiguous array of 6-vectors, else :class:`LayoutError` naming ``what``."""
    vec = [items[j].vector for j in range(nJ)]
    base = vec[0].ctypes.data
    if (vec[0].strides != (8,) or (writeable and not vec[0].flags.writeable)
            or any(x.ctypes.data - base != 48 * j for j, x in enumerate(vec))):
        raise LayoutError(f"{what} is not a contiguous array of 6-vectors")
    return base


def se3_array_base(items, n: int, what: str) -> int:
    """The address of n Pinocchio SE3 (``data.oMi``) stored as one contiguous array of [R (column-major) | t]
    (12 float64 each), else :class:`LayoutError` naming ``what``."""
    rot = [items[j].rotation for j in range(n)]
    base = rot[0].ctypes.data
    if (rot[0].strides != (8, 24) or items[0].translation.ctypes.data - base != 72
            or any(rot[j].ctypes.data - base != 96 * j for j in range(n))):
        raise LayoutError(f"{what} is not a contiguous array of [R | t]")
    return base


def address_table(model, datas, fexts, nv):
    """(N, 10) addresses of each stage's buffers, checked, and whether dtau_dq, dtau_dv are row-major.

    The kernels read J, dJ, dAdq, dAdv column-major (column k at 6 k), M as a symmetric matrix,
    dtau_dq and dtau_dv row- or column-major, oMi as contiguous [R (column-major) | t] and fext as
    contiguous 6-vectors; anything else raises :class:`LayoutError`.
    """
    nJ = model.njoints
    N = len(datas)
    addr = np.zeros((N, 10), dtype=np.int64)
    shapes = [(nv,), (nv, nv), (nv, nv), (nv, nv), (6, nv), (6, nv), (6, nv), (6, nv)]
    row, col = (nv * 8, 8), (8, nv * 8)
    dq_rows = None
    for i, (d, fx) in enumerate(zip(datas, fexts)):
        arrs = [getattr(d, name) for name in BUFFERS]
        for name, a, shp in zip(BUFFERS, arrs, shapes):
            if a.shape != shp or a.dtype != np.float64 or not a.flags.writeable:
                raise LayoutError(f"data.{name} is {a.shape} {a.dtype}")
        if arrs[0].strides != (8,) or arrs[3].strides not in (row, col):
            raise LayoutError("tau or M strides")
        if any(a.strides != (8, 48) for a in arrs[4:]):
            raise LayoutError("J, dJ, dAdq or dAdv is not column-major")
        if arrs[1].strides != arrs[2].strides or arrs[1].strides not in (row, col):
            raise LayoutError("dtau_dq, dtau_dv strides")
        rows = arrs[1].strides == row
        if dq_rows is not None and rows != dq_rows:
            raise LayoutError("layouts differ between Data")
        dq_rows = rows
        for k, a in enumerate(arrs):
            addr[i, k] = a.ctypes.data
        addr[i, OMI] = se3_array_base(d.oMi, nJ, "oMi")
        addr[i, FEXT] = sixvector_base(fx, nJ, "fext", writeable=True)
    check_aliasing(model, datas[0], fexts[0], addr[0], nv)
    return addr, bool(dq_rows)


def check_aliasing(model, d, fx, addr, nv):
    """What the kernels do, checked: fext written at its address reaches RNEA, and the results are read at
    the addresses of the buffers (which the calls neither move nor copy)."""
    nJ = model.njoints
    rng = np.random.default_rng(0)
    q = pin.randomConfiguration(model, -np.ones(model.nq), np.ones(model.nq))
    v, a = rng.standard_normal(nv), rng.standard_normal(nv)
    phi = rng.standard_normal((nJ, 6))
    phi[0] = 0.0
    fview = raw_view(addr[FEXT], 6 * nJ)
    fview[:] = phi.reshape(-1)
    pin.forwardKinematics(model, d, q)
    out = pin.computeRNEADerivatives(model, d, q, v, a, fx)
    ok = all(o.ctypes.data == addr[k] for o, k in zip(out, (DQ, DV, MASS)))
    ok &= all(getattr(d, name).ctypes.data == addr[k] for k, name in enumerate(BUFFERS))
    ok &= d.oMi[0].rotation.ctypes.data == addr[OMI]
    rd = model.createData()
    ref = pin.rnea(model, rd, q, v, a, pin.StdVec_Force([pin.Force(p) for p in phi]))
    ok &= bool(np.allclose(raw_view(addr[TAU], nv), ref, rtol=1e-12, atol=1e-12))
    ok &= bool(np.array_equal(raw_view(addr[DQ], nv * nv), out[0].reshape(-1, order="A")))
    ok &= bool(np.array_equal(d.M, d.M.T))  # read as symmetric
    pin.forwardKinematics(model, rd, q)
    H = np.array([rd.oMi[j].homogeneous[:3] for j in range(nJ)])
    got = raw_view(addr[OMI], 12 * nJ).reshape(nJ, 4, 3).transpose(0, 2, 1)
    ok &= bool(np.allclose(got, H, rtol=0, atol=1e-12))
    fview[:] = 0.0
    if not ok:
        raise LayoutError("Pinocchio's buffers move, or fext is copied")


def raw_view(address, n):
    """n float64 at an address, as a numpy array (for the checks)."""
    return np.ctypeslib.as_array((ctypes.c_double * n).from_address(int(address)))


# ---------------------------------------------------------------------------------------- contact forces
@njit(cache=True, inline="always")
def cross3(a0, a1, a2, b0, b1, b2):
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@njit(cache=True)
def joint_forces(Us, addr, nJ, cj, ci, cf, of, i0, i1):
    """fext of stages i0 to i1 from the world-aligned forces f_i and the joint placements oMi (i0, i1
    without defaults: numba's dispatch of an omitted argument costs ~60 us).

    Contact c on joint j = cj[c], at p_local in it: f_l = R_j^T f_w, the moment
    p_local x f_l (+ R_j^T tau_w for a surface contact); summed per joint.
    ci[c] = (row of f_w in f, row of tau_w or -1); cf[c, :3] = p_local.
    """
    nc = cj.shape[0]
    for i in range(i0, i1):
        oM = view_at(addr[i, OMI], 12 * nJ)
        fx = view_at(addr[i, FEXT], 6 * nJ)
        for c in range(nc):
            j = cj[c]
            for r in range(6):
                fx[6 * j + r] = 0.0
        for c in range(nc):
            j = cj[c]
            o = 12 * j  # R column-major, then the translation
            lo = of + ci[c, 0]
            f0, f1, f2 = Us[i, lo], Us[i, lo + 1], Us[i, lo + 2]
            l0 = oM[o] * f0 + oM[o + 1] * f1 + oM[o + 2] * f2  # R^T f
            l1 = oM[o + 3] * f0 + oM[o + 4] * f1 + oM[o + 5] * f2
            l2 = oM[o + 6] * f0 + oM[o + 7] * f1 + oM[o + 8] * f2
            m0, m1, m2 = cross3(cf[c, 0], cf[c, 1], cf[c, 2], l0, l1, l2)
            if ci[c, 1] >= 0:
                ao = of + ci[c, 1]
                t0, t1, t2 = Us[i, ao], Us[i, ao + 1], Us[i, ao + 2]
                m0 += oM[o] * t0 + oM[o + 1] * t1 + oM[o + 2] * t2
                m1 += oM[o + 3] * t0 + oM[o + 4] * t1 + oM[o + 5] * t2
                m2 += oM[o + 6] * t0 + oM[o + 7] * t1 + oM[o + 8] * t2
            b = 6 * j
            fx[b] += l0
            fx[b + 1] += l1
            fx[b + 2] += l2
            fx[b + 3] += m0
            fx[b + 4] += m1
            fx[b + 5] += m2
