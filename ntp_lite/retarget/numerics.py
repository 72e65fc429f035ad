"""Batched numerics of the solver: SO(3) logarithm with its Jacobian, robust losses, the block-tridiagonal
solve of the trajectory optimisation's normal equations, and BLAS thread limits."""

from __future__ import annotations

import numpy as np


def skew_many(v):
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], z, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def log3_many(E, jac=True):
    """Rotation vectors (N, 3) of rotation matrices (N, 3, 3) and, with ``jac``, Pinocchio's Jlog3 (N, 3, 3)."""
    tr = np.clip((np.trace(E, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    th = np.arccos(tr)
    vee = 0.5 * np.stack([E[..., 2, 1] - E[..., 1, 2], E[..., 0, 2] - E[..., 2, 0], E[..., 1, 0] - E[..., 0, 1]], -1)
    s = np.sin(th)
    small = th < 1e-4
    fac = np.where(small, 1.0 + th**2 / 6, th / np.where(small, 1.0, s))
    w = fac[..., None] * vee
    near_pi = th > np.pi - 1e-3
    if near_pi.any():  # rare: fall back to Pinocchio's log3 there
        import pinocchio as pin

        for i in np.flatnonzero(near_pi):
            w[i] = pin.log3(E[i])
    if not jac:
        return w, None
    W = skew_many(w)
    th2 = np.where(small, 1.0, th**2)
    c = np.where(small, 1.0 / 12.0, 1.0 / th2 - (1 + np.cos(th)) / (2 * np.where(small, 1.0, th * s)))
    JL = np.eye(3) + 0.5 * W + c[..., None, None] * (W @ W)
    return w, JL


def robust_weights(err: np.ndarray, scale: float, kind: str = "huber") -> np.ndarray:
    """IRLS weights psi(e) = rho'(e) / (2 e) of point errors ``err`` [m] for a Huber or Cauchy loss with
    ``scale`` [m] (scale 0: ones, plain least squares)."""
    if scale <= 0:
        return np.ones_like(err)
    if kind == "cauchy":
        return 1.0 / (1.0 + (err / scale) ** 2)
    return np.minimum(1.0, scale / np.maximum(err, 1e-12))


def robust_rho(err: np.ndarray, scale: float, kind: str = "huber") -> np.ndarray:
    """The robust loss rho(e) (= e^2 for small e) matching :func:`robust_weights`."""
    if scale <= 0:
        return err**2
    if kind == "cauchy":
        return scale**2 * np.log1p((err / scale) ** 2)
    return np.where(err <= scale, err**2, 2 * scale * err - scale**2)


def block_tridiag_solve(D: np.ndarray, O: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Solve H x = g for a symmetric positive-definite block-tridiagonal H by block Cholesky (LAPACK potrf /
    trsm / trsv per block; about 3x faster here than ``scipy.linalg.solveh_banded`` on the same matrix, whose
    band of half-width 2n - 1 is mostly zero).

    D (T, n, n) diagonal blocks, O (T-1, n, n) upper off-diagonal blocks H[t, t+1], g (T, n). Returns (T, n)."""
    from scipy.linalg import blas, lapack

    T, n = D.shape[:2]
    L = np.empty_like(D)
    W = np.empty((max(T - 1, 0), n, n))
    z = np.empty((T, n))
    S = D[0]
    for t in range(T):
        c, info = lapack.dpotrf(S, lower=1, clean=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"block {t} of the normal matrix is not positive definite")
        L[t] = c
        rhs = g[t] - W[t - 1].T @ z[t - 1] if t > 0 else g[t]
        z[t] = blas.dtrsv(c, rhs, lower=1)
        if t < T - 1:
            W[t] = blas.dtrsm(1.0, c, O[t], lower=1)
            S = D[t + 1] - W[t].T @ W[t]
    x = np.empty((T, n))
    for t in range(T - 1, -1, -1):
        rhs = z[t] - W[t] @ x[t + 1] if t < T - 1 else z[t]
        x[t] = blas.dtrsv(L[t], rhs, lower=1, trans=1)
    return x


def limit_blas_threads(n: int = 1) -> None:
    """Set the OpenBLAS thread count of this process (the small dense products here are slowest when BLAS
    threads fight over shared cores). A no-op where no OpenBLAS is loaded."""
    import ctypes

    import scipy.linalg  # noqa: F401 - load scipy's own OpenBLAS so it is limited too

    try:
        libs = {line.split()[-1] for line in open("/proc/self/maps") if "openblas" in line.lower()}
    except OSError:
        return
    for path in libs:
        try:
            h = ctypes.CDLL(path)
        except OSError:
            continue
        for name in (
            "scipy_openblas_set_num_threads64_",
            "scipy_openblas_set_num_threads",
            "openblas_set_num_threads64_",
            "openblas_set_num_threads",
        ):
            fn = getattr(h, name, None)
            if fn is not None:
                fn(int(n))
