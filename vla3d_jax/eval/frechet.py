"""Fréchet distance between Gaussians fitted to features (FID, P-FID), and feature statistics.

    d^2 = |mu_1 - mu_2|^2 + tr(S_1) + tr(S_2) - 2 tr( (S_1^(1/2) S_2 S_1^(1/2))^(1/2) )

The trace of the matrix square root is taken through symmetric eigendecompositions: S_1^(1/2)
from `eigh(S_1)`, then the eigenvalues of the symmetric PSD matrix S_1^(1/2) S_2 S_1^(1/2), whose
square roots sum to the trace (they equal those of S_1 S_2, so this is the usual formula without
a non-symmetric `sqrtm`). Eigenvalues that round below zero are clipped to 0. Everything runs in
float64 with numpy on the host: features are small next to the networks that produce them, and
FID is sensitive to precision.

`FeatureStats` accumulates the mean and covariance over batches exactly (Chan et al.'s pairwise
update), so features never need to be held all at once; the covariance is the unbiased one
(ddof 1), as `numpy.cov` and pytorch-fid use.
"""

import dataclasses
import os

import numpy as np
from jax.typing import ArrayLike


def _psd_sqrt(matrix: np.ndarray) -> np.ndarray:
    values, vectors = np.linalg.eigh(matrix)
    return (vectors * np.sqrt(np.clip(values, 0.0, None))) @ vectors.T


def _stats(name: str, mu: ArrayLike, sigma: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    mu, sigma = np.asarray(mu, np.float64), np.asarray(sigma, np.float64)
    if mu.ndim != 1 or sigma.shape != (mu.shape[0],) * 2:
        raise ValueError(f"{name}: need mu [D] and sigma [D, D], got {mu.shape} and {sigma.shape}")
    if not (np.isfinite(mu).all() and np.isfinite(sigma).all()):
        raise ValueError(f"{name}: mu and sigma must be finite")
    if not np.allclose(sigma, sigma.T, rtol=1e-6, atol=1e-8 * max(np.abs(sigma).max(), 1.0)):
        raise ValueError(f"{name}: sigma must be symmetric")
    return mu, (sigma + sigma.T) / 2


def frechet_distance(mu1: ArrayLike, sigma1: ArrayLike, mu2: ArrayLike, sigma2: ArrayLike) -> float:
    """Squared Fréchet distance between N(mu1, sigma1) and N(mu2, sigma2); mu [D], sigma [D, D]."""
    mu1, sigma1 = _stats("first", mu1, sigma1)
    mu2, sigma2 = _stats("second", mu2, sigma2)
    if mu1.shape != mu2.shape:
        raise ValueError(f"feature sizes differ: {mu1.shape[0]} and {mu2.shape[0]}")
    root1 = _psd_sqrt(sigma1)
    inner = root1 @ sigma2 @ root1
    trace_root = np.sum(np.sqrt(np.clip(np.linalg.eigvalsh((inner + inner.T) / 2), 0.0, None)))
    diff = mu1 - mu2
    value = diff @ diff + np.trace(sigma1) + np.trace(sigma2) - 2.0 * trace_root
    return float(max(value, 0.0))  # rounding can leave a tiny negative for equal Gaussians


@dataclasses.dataclass(frozen=True, eq=False)
class FeatureStats:
    """Running count, mean [D] and centred second moment [D, D] (float64) of feature vectors."""

    count: int
    mean: np.ndarray
    m2: np.ndarray  # sum over samples of (x - mean)(x - mean)^T

    @classmethod
    def empty(cls, dim: int) -> "FeatureStats":
        if not isinstance(dim, int) or dim < 1:
            raise ValueError(f"dim must be an int >= 1, got {dim!r}")
        return cls(0, np.zeros(dim), np.zeros((dim, dim)))

    @classmethod
    def from_features(cls, features: ArrayLike) -> "FeatureStats":
        """features: [N, D] -> their statistics."""
        x = np.asarray(features, np.float64)
        if x.ndim != 2 or not len(x):
            raise ValueError(f"features must be [N, D] with N >= 1, got shape {x.shape}")
        if not np.isfinite(x).all():
            bad = int(np.flatnonzero(~np.isfinite(x).all(1))[0])
            raise ValueError(f"features must be finite; row {bad} is not")
        mean = x.mean(0)
        centred = x - mean
        return cls(len(x), mean, centred.T @ centred)

    @property
    def dim(self) -> int:
        return self.mean.shape[0]

    def merge(self, other: "FeatureStats") -> "FeatureStats":
        """Statistics of the union of both sample sets."""
        if other.dim != self.dim:
            raise ValueError(f"feature sizes differ: {self.dim} and {other.dim}")
        if not other.count or not self.count:
            return other if not self.count else self
        n = self.count + other.count
        delta = other.mean - self.mean
        mean = self.mean + delta * (other.count / n)
        m2 = self.m2 + other.m2 + np.outer(delta, delta) * (self.count * other.count / n)
        return FeatureStats(n, mean, m2)

    def update(self, features: ArrayLike) -> "FeatureStats":
        """Add a batch of features [B, D]; returns the new statistics."""
        return self.merge(FeatureStats.from_features(features))

    @property
    def covariance(self) -> np.ndarray:
        """Unbiased covariance [D, D] (ddof 1); needs at least two samples."""
        if self.count < 2:
            raise ValueError(f"a covariance needs at least 2 samples, have {self.count}")
        return self.m2 / (self.count - 1)

    def save(self, path: str | os.PathLike) -> None:
        """Write `mu`, `sigma` and `count` to an .npz file (pytorch-fid reads mu / sigma too)."""
        np.savez(path, mu=self.mean, sigma=self.covariance, count=self.count)

    @staticmethod
    def load(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
        """Read (mu, sigma) from an .npz file with those keys (ours or pytorch-fid's)."""
        with np.load(path) as data:
            missing = {"mu", "sigma"} - set(data.files)
            if missing:
                raise ValueError(f"{path}: missing {sorted(missing)}; has {sorted(data.files)}")
            return np.asarray(data["mu"], np.float64), np.asarray(data["sigma"], np.float64)


def frechet_distance_from_stats(a: FeatureStats, b: FeatureStats) -> float:
    """Fréchet distance between the Gaussians of two accumulated feature sets."""
    return frechet_distance(a.mean, a.covariance, b.mean, b.covariance)
