"""Anderson acceleration of a fixed-point iteration u <- g(u) = u + f(u) (NumPy).

The static co-rotational load step is such an iteration: f(u) = K_R(u)^-1 (f_ext - f_int(u)), the
warped stiffness leaving out the geometric stiffness, so plain iteration converges linearly and, at
large rotations, not at all (a 40x4x4 cantilever to 55 degrees: 30 iterations a load step were not
enough from the eighth on). Anderson mixing (Walker & Ni 2011, "type II") takes the next iterate as
the combination of the last ``depth`` iterates whose residuals best cancel,

    gamma = argmin || f_k - dF gamma ||,   u_{k+1} = u_k + f_k - (dU + dF) gamma,

with dU, dF the differences of the remembered iterates and residuals: on a linear map it is GMRES,
and on that cantilever it settles every load step in 6-7 iterations (benchmarks/NOTES.md).
"""

from __future__ import annotations

import numpy as np


class AndersonMixing:
    """``next = mixing.step(u, f)``: the next iterate from the current one and its residual f = g(u) - u."""

    def __init__(self, depth: int = 5):
        if depth < 0:
            raise ValueError(f"depth must be >= 0, got {depth}")
        self.depth = int(depth)
        self._u: list[np.ndarray] = []
        self._f: list[np.ndarray] = []

    def reset(self) -> None:
        """Forget the history (after a change of the problem: a new load step)."""
        self._u.clear()
        self._f.clear()

    def step(self, u: np.ndarray, f: np.ndarray) -> np.ndarray:
        u = np.asarray(u, dtype=np.float64).reshape(-1)
        f = np.asarray(f, dtype=np.float64).reshape(-1)
        if self.depth == 0:
            return u + f
        self._u.append(u.copy())
        self._f.append(f.copy())
        del self._u[: -(self.depth + 1)], self._f[: -(self.depth + 1)]
        if len(self._u) == 1:
            return u + f
        dF = np.diff(np.stack(self._f, axis=1), axis=1)
        dU = np.diff(np.stack(self._u, axis=1), axis=1)
        # the least-squares problem through a scaled QR: columns of very different size are fine, and
        # dependent ones (a converged direction) get a zero coefficient instead of a huge one
        scale = np.linalg.norm(dF, axis=0)
        keep = scale > 1e-14 * max(float(np.linalg.norm(f)), 1e-300)
        if not keep.any():
            return u + f
        gamma = np.zeros(dF.shape[1])
        gamma[keep] = np.linalg.lstsq(dF[:, keep] / scale[keep], f, rcond=1e-12)[0] / scale[keep]
        return u + f - (dU + dF) @ gamma
