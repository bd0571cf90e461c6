"""The thesis's MLP (n → 40 → 30 → 3, ReLU) in numpy: scaling, forward pass, input Jacobian.

Inference for the control loop runs here (no torch): one sample costs a few microseconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

HIDDEN = (40, 30)


@dataclass(frozen=True)
class MinMax:
    """Min-max scaling to [0, 1] per column, fitted on training data only."""

    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def fit(cls, x: np.ndarray) -> MinMax:
        lo = x.min(axis=0)
        hi = x.max(axis=0)
        return cls(lo, hi)

    @property
    def span(self) -> np.ndarray:
        s = self.hi - self.lo
        return np.where(s > 1e-12, s, 1.0)

    def forward(self, x: np.ndarray) -> np.ndarray:
        return (x - self.lo) / self.span

    def inverse(self, z: np.ndarray) -> np.ndarray:
        return z * self.span + self.lo


@dataclass(frozen=True)
class MLPWeights:
    """Weights of one network; W are (in, out) so that y = x @ W + b."""

    w1: np.ndarray
    b1: np.ndarray
    w2: np.ndarray
    b2: np.ndarray
    w3: np.ndarray
    b3: np.ndarray

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in ("w1", "b1", "w2", "b2", "w3", "b3")}


def init_weights(n_in: int, rng: np.random.Generator, n_out: int = 3) -> MLPWeights:
    """PyTorch's default Linear initialisation: U(±1/√fan_in) for weights and biases."""
    sizes = (n_in, *HIDDEN, n_out)
    params = []
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
        bound = 1.0 / np.sqrt(fan_in)
        params.append(rng.uniform(-bound, bound, (fan_in, fan_out)))
        params.append(rng.uniform(-bound, bound, fan_out))
    return MLPWeights(*params)


def forward_scaled(w: MLPWeights, z: np.ndarray) -> np.ndarray:
    """Network output in scaled units for scaled inputs z (n, in)."""
    h1 = np.maximum(z @ w.w1 + w.b1, 0.0)
    h2 = np.maximum(h1 @ w.w2 + w.b2, 0.0)
    out: np.ndarray = h2 @ w.w3 + w.b3
    return out


class ForceModel:
    """A trained network with its scalers: physical inputs in, F̂_h (N) out."""

    def __init__(self, weights: MLPWeights, x_scale: MinMax, y_scale: MinMax) -> None:
        self.weights = weights
        self.x_scale = x_scale
        self.y_scale = y_scale
        # Fold the scalers into the first and last layers: one sample then costs three small
        # matrix products and two ReLUs.
        inv_span = 1.0 / x_scale.span
        self._w1 = weights.w1 * inv_span[:, None]
        self._b1 = weights.b1 - (x_scale.lo * inv_span) @ weights.w1
        self._w2, self._b2 = weights.w2, weights.b2
        self._w3 = weights.w3 * y_scale.span[None, :]
        self._b3 = weights.b3 * y_scale.span + y_scale.lo

    @property
    def n_inputs(self) -> int:
        return int(self.weights.w1.shape[0])

    def predict(self, x: np.ndarray) -> np.ndarray:
        """F̂_h (n, 3) for physical inputs x (n, n_inputs)."""
        h1 = np.maximum(x @ self._w1 + self._b1, 0.0)
        h2 = np.maximum(h1 @ self._w2 + self._b2, 0.0)
        out: np.ndarray = h2 @ self._w3 + self._b3
        return out

    def predict_one(self, x: np.ndarray) -> np.ndarray:
        """F̂_h (3,) for one input (n_inputs,): the control loop's call."""
        h1 = x @ self._w1
        h1 += self._b1
        np.maximum(h1, 0.0, out=h1)
        h2 = h1 @ self._w2
        h2 += self._b2
        np.maximum(h2, 0.0, out=h2)
        out: np.ndarray = h2 @ self._w3
        out += self._b3
        return out

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """∂F̂_h/∂x for each sample: (n, 3, n_inputs), physical units."""
        a1 = x @ self._w1 + self._b1
        m1 = (a1 > 0).astype(float)
        a2 = np.maximum(a1, 0.0) @ self._w2 + self._b2
        m2 = (a2 > 0).astype(float)
        # J = W3ᵀ · diag(m2) · W2ᵀ · diag(m1) · W1ᵀ, per sample.
        j2 = self._w3.T[None, :, :] * m2[:, None, :]  # (n, 3, 30)
        j1 = (j2 @ self._w2.T) * m1[:, None, :]  # (n, 3, 40)
        out: np.ndarray = j1 @ self._w1.T  # (n, 3, in)
        return out
