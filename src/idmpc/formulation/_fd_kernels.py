"""Compiled whole-horizon pieces of the forward-dynamics formulation (Appendix B).

Symbols as in :mod:`.forward_dynamics`: stage rows ``X[i] = [q_i, v_i, a_i]``
(row N holds q_N, v_N), ``A_q,i = dFD/dq``, ``A_v,i = dFD/dv`` side by side in
``dqv[i] = [A_q,i, A_v,i]`` (nv x 2 nv), ``Minv[i] = dFD/dtau = M_i^-1``.

:func:`rollout_stage` is what one stage of the rollout (B12)-(B13) does after its
``computeABADerivatives`` call: the copies of Pinocchio's outputs (through the
address table of :mod:`idmpc.stage.buffers`) and the explicit Euler step, in one
call instead of five numpy calls.

:func:`residual_diagonal` is everything of the residual after the rollout for
diagonal weights and no general constraint (the paper's setting): the stage
sensitivities, the costate recursion (B19)-(B27) in the variables
y_i = (lambda_{i+1}, w_i) of :mod:`.forward_dynamics`,

    y_{N-1} = (phi_q, phi_v + l_a,N-1),
    y_{i-1} = y_i G_i + c_i,   G_i = [[I, dtau I], [dtau A_q,i, I + dtau A_v,i]],
    c_i = (dtau l_q,i, dtau l_v,i + l_a,i-1 - l_a,i),

and F_u,i = S (l_tau,i + M_i^-1 w_i), in one call: the product y_i G_i needs only
w_i^T [A_q,i, A_v,i] (nv x 2 nv), half the flops of the dense G_i (and no band
matrix to fill, unlike the LAPACK band solve of the numpy path).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..stage.buffers import gather


@njit(cache=True, nogil=True)
def rollout_stage(table, X, i, dtau):
    """After a_i = FD(q_i, v_i, tau_i) (B12): copy the stage's outputs (``table``), then
    q_{i+1} = q_i + dtau v_i, v_{i+1} = v_i + dtau a_i (B13), in the rows of ``X``."""
    gather(table)
    nv = X.shape[1] // 3
    for j in range(nv):
        X[i + 1, j] = X[i, j] + dtau * X[i, nv + j]
        X[i + 1, nv + j] = X[i, nv + j] + dtau * X[i, 2 * nv + j]


@njit(cache=True, nogil=True)
def rollout_start(X, q0, v0, TAU, Us, act):
    """X[0] = (q_0, v_0) and the generalized torques TAU[i] = S^T u_i (u_i = Us[i, :nA])."""
    nv = X.shape[1] // 3
    for j in range(nv):
        X[0, j] = q0[j]
        X[0, nv + j] = v0[j]
    for i in range(TAU.shape[0]):
        for k in range(act.shape[0]):
            TAU[i, act[k]] = Us[i, k]


#: reassociation lets LLVM vectorise the sums (no assumption on NaN/inf: a non-finite residual
#: must stay non-finite for C/GMRES's divergence check)
_FAST = {"reassoc", "contract"}


@njit(cache=True, nogil=True, fastmath=_FAST)
def residual_diagonal(X, dqv, Minv, Us, act, W, C, CT, dtau, F, Y, la):
    """F_u of (B19)-(B27) for diagonal weights, no constraint (see the module docstring).

    ``W`` (6, nv): the weights of q, v, a, tau (stage) and q, v (terminal); ``C`` (R, 4, nv),
    R = N or 1 (time-invariant): the offsets c of the stage gradients W x - c of q, v, a,
    tau at stage i (row i, or row 0); ``CT`` (2, nv): the terminal ones. Outputs: ``F``
    (N, nx), whose first nA columns are written; ``Y`` (N, 2 nv) the costates y_i; ``la``
    (N, nv) the l_a,i.
    """
    N = X.shape[0] - 1
    nv = X.shape[1] // 3
    nA = act.shape[0]
    tv = C.shape[0] > 1
    z = np.empty(2 * nv)  # w_i^T [A_q,i, A_v,i], accumulated apart from Y (no aliasing)
    fu = np.empty(nA)
    # l_a,i = Q_a a_i - c_a,i: the acceleration penalty (40) at a_i = FD(...)
    for i in range(N):
        r = i if tv else 0
        for j in range(nv):
            la[i, j] = W[2, j] * X[i, 2 * nv + j] - C[r, 2, j]
    # y_{N-1} = (phi_q, phi_v + l_a,N-1)
    for j in range(nv):
        Y[N - 1, j] = W[4, j] * X[N, j] - CT[0, j]
        Y[N - 1, nv + j] = W[5, j] * X[N, nv + j] - CT[1, j] + la[N - 1, j]
    for i in range(N - 1, 0, -1):
        r = i if tv else 0
        # y_{i-1} = y_i G_i + c_i: lambda part l + dtau w A_q + dtau l_q, w part
        # dtau l + w + dtau w A_v + dtau l_v + l_a,i-1 - l_a,i
        for j in range(2 * nv):
            z[j] = 0.0
        for k in range(nv):
            wk = dtau * Y[i, nv + k]
            for j in range(2 * nv):
                z[j] += wk * dqv[i, k, j]
        for j in range(nv):
            Y[i - 1, j] = Y[i, j] + dtau * (W[0, j] * X[i, j] - C[r, 0, j]) + z[j]
            Y[i - 1, nv + j] = (Y[i, nv + j] + dtau * (Y[i, j] + W[1, j] * X[i, nv + j] - C[r, 1, j])
                                + la[i - 1, j] - la[i, j] + z[nv + j])
    # F_u,i = S (l_tau,i + M_i^-1 w_i): (M^-1 w)[act] = sum_k w_k M^-1[k, act]
    for i in range(N):
        r = i if tv else 0
        for m in range(nA):
            c = act[m]
            fu[m] = W[3, c] * Us[i, m] - C[r, 3, c]
        for k in range(nv):
            wk = Y[i, nv + k]
            for m in range(nA):
                fu[m] += wk * Minv[i, k, act[m]]
        for m in range(nA):
            F[i, m] = fu[m]
