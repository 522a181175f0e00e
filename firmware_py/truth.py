"""Ground truth of a simulated robot, for measuring a run (never seen by the controller).

`TruthLog(plant, table)` is a `SimClock` listener (`clock.add_listener(truth)`): as the
simulated clock advances it samples the plant's *true* transverse error xi (the phase
tracker on the plant's exact state, every `every_s`), so a run's metrics can report what
the robot really did beside what its estimator believed. The plant is anything with a
state vector `x` = [vartheta, varphi, dvartheta, dvarphi] (rad, rad/s); only the sim
backend attaches one.
"""
from __future__ import annotations

from firmware_py.phase import PhaseTracker


class TruthLog:
    """Ground truth of the simulated robot (sim backend only; never seen by the controller):
    the plant's true transverse error, sampled as the simulated clock advances."""

    def __init__(self, plant, table, every_s: float = 0.01, max_samples: int = 1 << 16):
        self.plant, self.tracker, self.every = plant, PhaseTracker(table), every_s
        self.t, self.xi = [], []
        self.max_abs_xi = [0.0, 0.0, 0.0]
        self._next = 0.0
        # bounded memory for any run length: when max_samples are kept, every other one is
        # dropped and the sampling interval doubles (uniform over the run); max |xi| is exact
        self._cap = max(16, max_samples)

    def __call__(self, t0: float, t1: float) -> None:
        if t1 >= self._next:
            self._next = t1 + self.every
            ph = self.tracker.update(self.plant.x)
            self.t.append(t1)
            self.xi.append(ph.xi)
            self.max_abs_xi = [max(m, abs(float(v))) for m, v in zip(self.max_abs_xi, ph.xi)]
            if len(self.t) >= self._cap:
                del self.t[1::2], self.xi[1::2]
                self.every *= 2

    def metrics(self, t_converged: float) -> dict:
        """max |xi| and the RMS of the true xi after the (clock) time t_converged."""
        import numpy as np
        t = np.asarray(self.t)
        xi = np.asarray(self.xi)
        m = t >= t_converged
        out = {"max_abs_xi_true": list(self.max_abs_xi)}
        if m.any():
            out["rms_xi_true_after_converge"] = np.sqrt(np.mean(xi[m] ** 2, axis=0)).tolist()
        return out
