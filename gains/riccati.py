"""Periodic Riccati solvers, Floquet multipliers and the controllability Gramian.

Continuous periodic LQR on d z/d theta = A(theta) z + B(theta) w (period Tp):
  -dP/dtheta = A^T P + P A - P B R^-1 B^T P + Q,  P(theta + Tp) = P(theta),  w = K z,
  K = -R^-1 B^T P.
Both methods discretise the Hamiltonian flow H = [[A, -B R^-1 B^T], [-Q, -A^T]] on N equal
cells with the 4th-order Magnus integrator (two Gauss points per cell, one matrix
exponential per cell):
- "schur": the monodromy M = prod Phi_k; its stable invariant subspace, from the ordered
  real Schur form (eigenvalues inside the unit circle first), gives P(0) = Z21 Z11^-1;
  P on the grid follows by one backward pass.
- "sweep": the backward Riccati recursion P_k = (Psi21 + Psi22 P_{k+1})(Psi11 + Psi12 P_{k+1})^-1
  (Psi = Phi_k^-1), iterated period after period from P = 0 to its periodic fixed point.
The closed-loop Floquet multipliers come from the closed-loop state propagators.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.linalg import expm, schur

GAUSS = (0.5 - math.sqrt(3) / 6, 0.5 + math.sqrt(3) / 6)


class RiccatiError(ValueError):
    """The periodic LQR problem is ill-posed or its solution is not stabilizing."""


@dataclass
class PeriodicLQRResult:
    """Result of a periodic LQR design (python-control `lqr` style result object).

    theta: (N,) nodes; P: (N, n, n); K: (N, m, n) with w = K z; floquet: (n,) closed-loop
    multipliers; method; iterations (sweep periods, 1 for schur); Q, R used.
    """

    theta: np.ndarray
    P: np.ndarray
    K: np.ndarray
    floquet: np.ndarray
    method: str
    iterations: int
    Q: np.ndarray
    R: np.ndarray
    closed_loop_monodromy: np.ndarray = field(repr=False, default=None)

    @property
    def floquet_abs_max(self) -> float:
        return float(np.max(np.abs(self.floquet)))


def _as_input_matrix(B: np.ndarray) -> np.ndarray:
    return B[..., None] if B.ndim == 2 else B


def _check_weights(Q: np.ndarray, R: np.ndarray, n: int, m: int):
    Q = np.atleast_2d(np.asarray(Q, dtype=float))
    R = np.atleast_2d(np.asarray(R, dtype=float))
    if Q.shape != (n, n) or R.shape != (m, m):
        raise RiccatiError(f"weights have shapes Q {Q.shape}, R {R.shape}; expected ({n},{n}), ({m},{m})")
    if not (np.all(np.isfinite(Q)) and np.all(np.isfinite(R))):
        raise RiccatiError("weights Q and R must be finite")
    if not np.allclose(Q, Q.T) or np.min(np.linalg.eigvalsh(Q)) < -1e-12 * max(1.0, np.abs(Q).max()):
        raise RiccatiError(f"Q must be symmetric positive semidefinite (eigenvalues {np.linalg.eigvalsh(Q)})")
    if not np.allclose(R, R.T) or np.min(np.linalg.eigvalsh(R)) <= 0:
        raise RiccatiError(f"R must be symmetric positive definite (eigenvalues {np.linalg.eigvalsh(R)})")
    return Q, R


class HamiltonianFlow:
    """Cell propagators of the LQR Hamiltonian on N equal cells of one period."""

    def __init__(self, A_of: Callable, B_of: Callable, Q, R, period: float = 2 * math.pi,
                 n_cells: int = 2048, Q_of: Callable | None = None):
        self.period, self.N = float(period), int(n_cells)
        h = self.period / self.N
        self.h = h
        self.theta = np.arange(self.N) * h
        pts = np.concatenate([self.theta + GAUSS[0] * h, self.theta + GAUSS[1] * h])
        A = np.asarray(A_of(pts), dtype=float)
        B = _as_input_matrix(np.asarray(B_of(pts), dtype=float))
        n, m = A.shape[-1], B.shape[-1]
        self.n, self.m = n, m
        Qc = Q if Q_of is None else Q_of(np.array([0.0]))[0]
        self.Q, self.R = _check_weights(Qc, R, n, m)
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
            raise RiccatiError("system matrices A(theta), B(theta) are not finite")
        Rinv = np.linalg.inv(self.R)
        Qp = np.broadcast_to(self.Q, A.shape) if Q_of is None else np.asarray(Q_of(pts))
        H = np.zeros((pts.size, 2 * n, 2 * n))
        H[:, :n, :n] = A
        H[:, :n, n:] = -B @ Rinv @ np.swapaxes(B, -1, -2)
        H[:, n:, :n] = -Qp
        H[:, n:, n:] = -np.swapaxes(A, -1, -2)
        H1, H2 = H[: self.N], H[self.N:]
        comm = H2 @ H1 - H1 @ H2
        omega = 0.5 * h * (H1 + H2) + (math.sqrt(3) / 12) * h * h * comm
        self.Phi = expm(omega)
        self.Psi = expm(-omega)
        self.A_gauss, self.B_gauss, self.Rinv = (A[: self.N], A[self.N:]), (B[: self.N], B[self.N:]), Rinv

    def monodromy(self) -> np.ndarray:
        M = np.eye(2 * self.n)
        for P in self.Phi:
            M = P @ M
        return M

    def backward_pass(self, P_end: np.ndarray) -> np.ndarray:
        """P on the nodes from P(period) = P_end by the exact cell Riccati maps, (N, n, n)."""
        n = self.n
        out = np.empty((self.N, n, n))
        P = P_end
        for k in range(self.N - 1, -1, -1):
            P = _riccati_step(self.Psi[k], P, n)
            out[k] = P
        return out

    def gains(self, P: np.ndarray, B_nodes: np.ndarray) -> np.ndarray:
        """K = -R^-1 B^T P at the nodes, (N, m, n)."""
        B = _as_input_matrix(B_nodes)
        return -self.Rinv @ np.swapaxes(B, -1, -2) @ P

    def closed_loop_monodromy(self, P: np.ndarray) -> np.ndarray:
        """prod (Phi11 + Phi12 P_k): the closed-loop state monodromy, (n, n)."""
        n = self.n
        M = np.eye(n)
        for k in range(self.N):
            Ph = self.Phi[k]
            M = (Ph[:n, :n] + Ph[:n, n:] @ P[k]) @ M
        return M


def solve_schur(flow: HamiltonianFlow, blocks: int = 32) -> tuple[np.ndarray, int]:
    """P(0) from the stable invariant subspace of the monodromy, by an ordered real Schur form.

    The one-period monodromy of an unstable plant is too ill-conditioned to factor
    directly (its eigenvalues span ~1e25 here), so the period is split into `blocks`
    spans with propagators Phi_j and the ordered Schur form is taken of the block-cyclic
    lifted monodromy C (C[j+1, j] = Phi_j), whose eigenvalues mu satisfy mu^m = lambda: the
    same stable/unstable split, with the spread reduced to its m-th root. The stable
    subspace at theta = 0 is the range of the first block row of the ordered Schur basis.
    """
    n, N = flow.n, flow.N
    m = blocks
    while N % m:
        m //= 2
    per = N // m
    d = 2 * n
    C = np.zeros((m * d, m * d))
    for j in range(m):
        Phi = np.eye(d)
        for k in range(j * per, (j + 1) * per):
            Phi = flow.Phi[k] @ Phi
        jn = (j + 1) % m
        C[jn * d:(jn + 1) * d, j * d:(j + 1) * d] = Phi
    T, Z, sdim = schur(C, output="real", sort="iuc")
    if sdim != m * n:
        raise RiccatiError(f"the Hamiltonian monodromy has {sdim} of {m * d} eigenvalues "
                           f"inside the unit circle, expected {m * n}: (A, B) is not "
                           f"stabilizable, Q is not detectable, or the weights Q, R are too "
                           f"extreme for the numerics")
    U, sv, _ = np.linalg.svd(Z[:d, :sdim], full_matrices=False)
    if sv[n - 1] < 1e-10 * sv[0]:
        raise RiccatiError("degenerate stable subspace")
    X, Y = U[:n, :n], U[n:, :n]
    if np.linalg.cond(X) > 1e12:
        raise RiccatiError("stable subspace is not a graph over the state (ill-conditioned X)")
    P0 = np.linalg.solve(X.T, Y.T).T
    return 0.5 * (P0 + P0.T), 1


def _riccati_step(Ps: np.ndarray, P: np.ndarray, n: int) -> np.ndarray:
    """One backward Riccati map through a propagator Ps = Phi^-1: (Ps21 + Ps22 P)(Ps11 + Ps12 P)^-1."""
    X = Ps[:n, :n] + Ps[:n, n:] @ P
    Y = Ps[n:, :n] + Ps[n:, n:] @ P
    Pn = np.linalg.solve(X.T, Y.T).T
    return 0.5 * (Pn + Pn.T)


def solve_sweep(flow: HamiltonianFlow, tol: float = 1e-12, max_periods: int = 500,
                block: int = 16):
    """Backward sweep from P = 0, period after period, to the periodic fixed point.

    The backward Riccati recursion is applied through propagators of `block` consecutive
    cells (short spans keep them well conditioned even when the one-period monodromy is
    not); once P(0) is periodic to `tol`, one cell-by-cell pass fills the grid.
    Returns (P on the nodes (N, n, n), periods used).
    """
    n = flow.n
    while flow.N % block:
        block //= 2
    blocks = []
    for j in range(flow.N // block):
        Psi = np.eye(2 * n)
        for k in range((j + 1) * block - 1, j * block - 1, -1):
            Psi = flow.Psi[k] @ Psi
        blocks.append(Psi)
    P_end = np.zeros((n, n))
    for it in range(1, max_periods + 1):
        P = P_end
        for Ps in reversed(blocks):
            P = _riccati_step(Ps, P, n)
        if not np.all(np.isfinite(P)):
            raise RiccatiError("backward sweep diverged")
        done = np.max(np.abs(P - P_end)) <= tol * max(1e-300, np.max(np.abs(P)))
        P_end = P
        if done:
            return flow.backward_pass(P_end), it
    raise RiccatiError(f"backward sweep did not converge in {max_periods} periods")


def periodic_lqr(A_of: Callable, B_of: Callable, Q, R, period: float = 2 * math.pi,
                 n_cells: int = 2048, method: str = "schur", flow: HamiltonianFlow | None = None,
                 Q_of: Callable | None = None) -> PeriodicLQRResult:
    """Periodic LQR gains on the node grid.

    A_of(theta (k,)) -> (k, n, n); B_of(theta) -> (k, n) or (k, n, m); Q (n, n) psd;
    R (m, m) pd (scalar accepted). Raises RiccatiError if the design is ill-posed or the
    closed loop is not exponentially stable (a Floquet multiplier on/outside the unit circle).
    """
    flow = flow or HamiltonianFlow(A_of, B_of, Q, R, period, n_cells, Q_of=Q_of)
    if method == "schur":
        P0, iters = solve_schur(flow)
        P = flow.backward_pass(P0)
    elif method == "sweep":
        P, iters = solve_sweep(flow)
    else:
        raise ValueError(f"unknown Riccati method {method!r} (schur, sweep)")
    if np.min(np.linalg.eigvalsh(P)) < -1e-9 * np.max(np.abs(P)):
        raise RiccatiError("periodic Riccati solution is not positive semidefinite")
    B_nodes = np.asarray(B_of(flow.theta), dtype=float)
    K = flow.gains(P, B_nodes)
    Mcl = flow.closed_loop_monodromy(P)
    mult = np.linalg.eigvals(Mcl)
    res = PeriodicLQRResult(flow.theta, P, K, mult, method, iters, flow.Q, flow.R, Mcl)
    if res.floquet_abs_max >= 1.0:
        raise RiccatiError(f"closed loop not stable: Floquet multipliers {np.abs(mult)}")
    return res


def floquet_multipliers(A_of: Callable, period: float = 2 * math.pi, n_cells: int = 2048):
    """Floquet multipliers of d z/d theta = A(theta) z (4th-order Magnus), (n,)."""
    return np.linalg.eigvals(monodromy(A_of, period, n_cells))


def cell_propagators(A_of: Callable, period: float = 2 * math.pi, n_cells: int = 2048):
    """Magnus-4 propagators of z' = A z over N equal cells, (N, n, n)."""
    h = period / n_cells
    th = np.arange(n_cells) * h
    A1 = np.asarray(A_of(th + GAUSS[0] * h))
    A2 = np.asarray(A_of(th + GAUSS[1] * h))
    omega = 0.5 * h * (A1 + A2) + (math.sqrt(3) / 12) * h * h * (A2 @ A1 - A1 @ A2)
    return expm(omega)


def monodromy(A_of: Callable, period: float = 2 * math.pi, n_cells: int = 2048) -> np.ndarray:
    Ph = cell_propagators(A_of, period, n_cells)
    M = np.eye(Ph.shape[-1])
    for P in Ph:
        M = P @ M
    return M


def controllability_gramian(A_of: Callable, B_of: Callable, period: float = 2 * math.pi,
                            n_cells: int = 2048) -> np.ndarray:
    """Reachability Gramian over one period, W = int_0^Tp Phi(Tp, s) B B^T Phi(Tp, s)^T ds.

    Accumulated in square-root form (W = S^T S, S updated by QR each cell, Gauss
    quadrature inside the cell), which keeps the small eigenvalues meaningful when the
    open-loop monodromy spans many orders of magnitude. Returns (W (n, n), eigenvalues of W
    (n,) ascending, computed as the squared singular values of the factor S - forming
    S^T S first would bury the small ones under the rounding of the largest).
    """
    h = period / n_cells
    Ph = cell_propagators(A_of, period, n_cells)
    th = np.arange(n_cells) * h
    cols = []
    for g in GAUSS:
        s = th + g * h
        A = np.asarray(A_of(s))
        B = _as_input_matrix(np.asarray(B_of(s)))
        cols.append(expm(A * ((1 - g) * h)) @ B * math.sqrt(0.5 * h))   # (N, n, m)
    n = Ph.shape[-1]
    S = np.zeros((0, n))
    for k in range(n_cells):
        stack = [S @ Ph[k].T] + [np.swapaxes(c[k], -1, -2) for c in cols]
        S = np.linalg.qr(np.vstack(stack), mode="r")
    W = S.T @ S
    eig = np.sort(np.linalg.svd(S, compute_uv=False) ** 2)
    return 0.5 * (W + W.T), eig
