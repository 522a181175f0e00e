"""The synchronization terms of law (21): n(theta) from (19), b(theta), and their bounds.

n is the unique 2*pi-periodic solution of dn/dtheta = -A1^T n - A2^T with
A1 = A_xi + B_xi K and A2 = A_h + B_h K (Theorem 1). Forward in theta this equation is as
unstable as the closed loop is stable, so it is solved backward: with the Magnus-4
backward propagator of the affine system over one period, n(0) = Psi n(2 pi) + c and
periodicity gives the linear solve (I - Psi) n0 = c. b = B_xi^T n + B_h.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from gains.riccati import GAUSS


class SyncDesignError(ValueError):
    """Theorem 1's condition fails (b(theta) too close to zero or changing sign)."""


@dataclass
class SyncTerms:
    """n (N, 3), b (N,) on the nodes theta (N,); min |b|, sup 1/|b|, sign of b."""

    theta: np.ndarray
    n: np.ndarray
    b: np.ndarray

    @property
    def min_abs_b(self) -> float:
        return float(np.min(np.abs(self.b)))

    @property
    def sup_inv_b(self) -> float:
        return float(np.max(1.0 / np.abs(self.b)))


def hermite_gain(theta_nodes, P_nodes, dP_nodes, period=2 * math.pi):
    """Callable P(theta): cubic Hermite interpolation of P with its exact derivative."""
    N = theta_nodes.size
    h = period / N

    def P_of(theta):
        theta = np.mod(np.asarray(theta, dtype=float), period)
        k = np.minimum((theta / h).astype(int), N - 1)
        s = theta / h - k
        k1 = (k + 1) % N
        h00 = (1 + 2 * s) * (1 - s) ** 2
        h10 = s * (1 - s) ** 2
        h01 = s * s * (3 - 2 * s)
        h11 = s * s * (s - 1)
        w = lambda c: c[:, None, None]
        return (w(h00) * P_nodes[k] + w(h10 * h) * dP_nodes[k]
                + w(h01) * P_nodes[k1] + w(h11 * h) * dP_nodes[k1])

    return P_of


def riccati_derivative(A, B, P, Q, Rinv):
    """dP/dtheta = -(A^T P + P A - P B R^-1 B^T P + Q) at each node, (N, n, n)."""
    Bm = B[..., None] if B.ndim == 2 else B
    PB = P @ Bm
    return -(np.swapaxes(A, -1, -2) @ P + P @ A - PB @ Rinv @ np.swapaxes(PB, -1, -2) + Q)


def solve_n(A1_of, A2_of, period: float = 2 * math.pi, n_cells: int = 2048):
    """Periodic solution n of dn/dtheta = -A1^T n - A2^T on the node grid, (N, n)."""
    h = period / n_cells
    th = np.arange(n_cells) * h

    def gen(s):
        A1 = np.asarray(A1_of(s))
        A2 = np.asarray(A2_of(s))
        d = A1.shape[-1]
        G = np.zeros((s.size, d + 1, d + 1))
        G[:, :d, :d] = -np.swapaxes(A1, -1, -2)
        G[:, :d, d] = -A2
        return G

    G1, G2 = gen(th + GAUSS[0] * h), gen(th + GAUSS[1] * h)
    omega = 0.5 * h * (G1 + G2) + (math.sqrt(3) / 12) * h * h * (G2 @ G1 - G1 @ G2)
    back = expm(-omega)                   # maps z(theta_{k+1}) -> z(theta_k)
    d = G1.shape[-1] - 1
    Psi = np.eye(d + 1)
    for k in range(n_cells - 1, -1, -1):
        Psi = back[k] @ Psi
    n0 = np.linalg.solve(np.eye(d) - Psi[:d, :d], Psi[:d, d])
    out = np.empty((n_cells, d))
    z = np.append(n0, 1.0)
    for k in range(n_cells - 1, -1, -1):
        z = back[k] @ z
        z[d] = 1.0
        out[k] = z[:d]
    return out


def sync_terms(theta, n, B_xi, B_h, b_min: float = 1e-3) -> SyncTerms:
    """b = B_xi^T n + B_h on the nodes; refuse a design violating Theorem 1's condition."""
    b = np.einsum("ki,ki->k", B_xi, n) + B_h
    st = SyncTerms(theta, n, b)
    if not np.all(np.isfinite(b)):
        raise SyncDesignError("b(theta) is not finite")
    if np.min(b) * np.max(b) <= 0:
        raise SyncDesignError(f"b(theta) = n^T B_xi + B_h changes sign (range {np.min(b):.4g} .. "
                              f"{np.max(b):.4g}): Theorem 1 needs |b| >= b_min > 0, so the "
                              f"sliding-mode law (21) is not defined for this design")
    if st.min_abs_b < b_min:
        raise SyncDesignError(f"min |b(theta)| = {st.min_abs_b:.3g} is below the threshold "
                              f"{b_min:g}: the sync term k/b would be unbounded")
    return st
