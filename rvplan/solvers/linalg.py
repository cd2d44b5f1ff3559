"""Block-banded linear algebra for the Newton system.

The Hessian of J_h in time-major tangent coordinates is block-pentadiagonal: K blocks of
size b (b = n_agents · dim M), stored as

* ``diag[k]``  = H[k, k]      (K, b, b)
* ``sub1[k]``  = H[k, k − 1]  (K, b, b), ``sub1[0]`` unused
* ``sub2[k]``  = H[k, k − 2]  (K, b, b), ``sub2[0]``, ``sub2[1]`` unused

Pairs of consecutive blocks form super-blocks of size 2b, and the matrix becomes
block-*tridiagonal*; its Cholesky factorisation is one ``lax.scan`` of dense 2b × 2b
Cholesky factors. Cost O(K b³), memory O(K b²); nothing of size (K b)² is ever formed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.scipy.linalg import solve_triangular


def _super_blocks(diag, sub1, sub2):
    """Block-tridiagonal form with 2b × 2b blocks; K is padded to even with identities."""
    K, b, _ = diag.shape
    if K % 2:
        eye = jnp.eye(b, dtype=diag.dtype)[None]
        zero = jnp.zeros((1, b, b), diag.dtype)
        diag, sub1, sub2 = jnp.concatenate([diag, eye]), jnp.concatenate([sub1, zero]), jnp.concatenate([sub2, zero])
    d0, d1 = diag[0::2], diag[1::2]
    s1_in = sub1[1::2]  # H[2s+1, 2s]
    s1_out = sub1[0::2]  # H[2s, 2s-1]
    s2_a, s2_b = sub2[0::2], sub2[1::2]  # H[2s, 2s-2], H[2s+1, 2s-1]
    top = jnp.concatenate([d0, jnp.swapaxes(s1_in, 1, 2)], axis=2)
    bottom = jnp.concatenate([s1_in, d1], axis=2)
    S = jnp.concatenate([top, bottom], axis=1)
    zero = jnp.zeros_like(s2_a)
    T = jnp.concatenate(
        [jnp.concatenate([s2_a, s1_out], axis=2), jnp.concatenate([zero, s2_b], axis=2)], axis=1
    )  # T[s] = H[super s, super s-1]
    return S, T


def _pair_rows(rhs):
    """(K, b) right-hand side as (S, 2b) super-block rows (K padded to even with zeros)."""
    K, b = rhs.shape
    r = rhs if K % 2 == 0 else jnp.concatenate([rhs, jnp.zeros((1, b), rhs.dtype)])
    return r.reshape(-1, 2 * b)


def _factor_scan(diag, sub1, sub2, r=None):
    """The block Cholesky factors (L, C) per super-block, in one scan; with super-block rows
    ``r`` (S, 2b) the forward substitution L y = r runs in the same scan (y; else None)."""
    S, T = _super_blocks(diag, sub1, sub2)
    b2 = S.shape[-1]
    forward = r is not None
    r = r if forward else jnp.zeros(S.shape[:2], S.dtype)

    def step(carry, inp):
        L_prev, y_prev = carry
        S_s, T_s, r_s = inp
        # C = T_s L_prev^{-T}: solve L_prev Cᵀ = T_sᵀ.
        C = solve_triangular(L_prev, T_s.T, lower=True).T
        L = jnp.linalg.cholesky(S_s - C @ C.T)
        y = solve_triangular(L, r_s - C @ y_prev, lower=True) if forward else y_prev
        return (L, y), (L, C, y)

    # The first super-block has no predecessor: an identity factor and zero coupling.
    T = T.at[0].set(jnp.zeros_like(T[0]))
    init = (jnp.eye(b2, dtype=diag.dtype), jnp.zeros(b2, r.dtype))
    _, (L, C, y) = jax.lax.scan(step, init, (S, T, r))
    return L, C, (y if forward else None)


def _back(L, C, y, K):
    """The back substitution Lᵀ x = y of the block factors: x (K, b)."""

    def back(x_next, inp):
        L_s, C_next, y_s = inp
        x = solve_triangular(L_s.T, y_s - C_next.T @ x_next, lower=False)
        return x, x

    C_next = jnp.concatenate([C[1:], jnp.zeros_like(C[:1])])
    _, x = jax.lax.scan(back, jnp.zeros(y.shape[-1], y.dtype), (L, C_next, y), reverse=True)
    return x.reshape(2 * x.shape[0], -1)[:K]


def banded_factor(diag, sub1, sub2):
    """Block Cholesky factors of a symmetric positive-definite block-pentadiagonal H.

    Returns ``(L, C, ok)``: per super-block the lower factor L_s (S, 2b, 2b) and the
    coupling C_s = T_s L_{s−1}^{-T}, and whether H was numerically positive definite (no
    NaN in the factors). ``banded_factor_solve`` solves with them (for many right-hand
    sides; one solve is ``banded_solve``).
    """
    L, C, _ = _factor_scan(diag, sub1, sub2)
    return L, C, jnp.all(jnp.isfinite(L))


def banded_factor_solve(L, C, rhs):
    """Solve H x = rhs (K, b) with the factors of ``banded_factor``."""

    def forward(y_prev, inp):
        L_s, C_s, r_s = inp
        y = solve_triangular(L_s, r_s - C_s @ y_prev, lower=True)
        return y, y

    _, y = jax.lax.scan(forward, jnp.zeros(L.shape[-1], rhs.dtype), (L, C, _pair_rows(rhs)))
    return _back(L, C, y, rhs.shape[0])


def banded_solve(diag, sub1, sub2, rhs):
    """Solve H x = rhs for a symmetric positive-definite block-pentadiagonal H.

    The factorisation and the forward substitution run in one scan (the right-hand side is
    known when the factors are formed), then the back substitution: two sequential loops,
    not three (measured in one process, alternating: K = 129 blocks of b = 4, 0.515 -> 0.490 ms;
    each of the 65 steps is ~7 µs, mostly the per-call cost of the LAPACK custom calls on
    small blocks).

    Args:
      diag, sub1, sub2: (K, b, b) blocks as in the module docstring.
      rhs: (K, b).

    Returns:
      ``(x, ok)``: the solution (K, b) and whether H was numerically positive definite
      (the factorisation produced no NaN). Where ``ok`` is False, x is meaningless.
    """
    L, C, y = _factor_scan(diag, sub1, sub2, _pair_rows(rhs))
    x = _back(L, C, y, rhs.shape[0])
    return x, jnp.all(jnp.isfinite(L)) & jnp.all(jnp.isfinite(x))


def banded_matvec(diag, sub1, sub2, x):
    """H x for the block-pentadiagonal H (used for model decreases and tests)."""
    out = jnp.einsum("kij,kj->ki", diag, x)
    out = out.at[1:].add(jnp.einsum("kij,kj->ki", sub1[1:], x[:-1]))
    out = out.at[:-1].add(jnp.einsum("kji,kj->ki", sub1[1:], x[1:]))
    out = out.at[2:].add(jnp.einsum("kij,kj->ki", sub2[2:], x[:-2]))
    out = out.at[:-2].add(jnp.einsum("kji,kj->ki", sub2[2:], x[2:]))
    return out


def banded_to_dense(diag, sub1, sub2):
    """The dense matrix (for tests and small problems only)."""
    K, b, _ = diag.shape
    H = jnp.zeros((K, b, K, b), diag.dtype)
    k = jnp.arange(K)
    H = H.at[k, :, k, :].set(diag)
    H = H.at[k[1:], :, k[:-1], :].set(sub1[1:])
    H = H.at[k[:-1], :, k[1:], :].set(jnp.swapaxes(sub1[1:], 1, 2))
    H = H.at[k[2:], :, k[:-2], :].set(sub2[2:])
    H = H.at[k[:-2], :, k[2:], :].set(jnp.swapaxes(sub2[2:], 1, 2))
    return H.reshape(K * b, K * b)
