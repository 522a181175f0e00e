"""The protocol every plant model follows: control-affine x' = f(x) + g(x) u.

Shapes: x (n,), u scalar (single input), f(x) (n,), g(x) (n,), jacobians (n, n).
Jacobians are exact (analytic); nothing here differentiates numerically.
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class ControlAffinePlant(Protocol):
    """A single-input control-affine plant."""

    n_states: int

    def f(self, x: np.ndarray) -> np.ndarray:
        """Drift f(x), shape (n,)."""

    def g(self, x: np.ndarray) -> np.ndarray:
        """Input vector g(x), shape (n,)."""

    def f_x(self, x: np.ndarray) -> np.ndarray:
        """df/dx, shape (n, n), exact."""

    def g_x(self, x: np.ndarray) -> np.ndarray:
        """dg/dx, shape (n, n), exact."""

    def energy(self, x: np.ndarray) -> float:
        """Total mechanical energy, J (where it applies)."""
