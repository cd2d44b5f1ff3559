"""Block-banded linear algebra for the Newton system.

The Hessian of J_h in time-major tangent coordinates is block-pentadiagonal: K blocks of
size b (b = n_agents · dim M), stored as

* ``diag[k]``  = H[k, k]      (K, b, b)
* ``sub1[k]``  = H[k, k − 1]  (K, b, b), ``sub1[0]`` unused
* ``sub2[k]``  = H[k, k − 2]  (K, b, b), ``sub2[0]``, ``sub2[1]`` unused

With LAPACK, pairs of consecutive blocks form super-blocks of size 2b, and the matrix becomes
block-*tridiagonal*; its Cholesky factorisation is one loop of dense 2b × 2b Cholesky
factors (half the library calls of b × b ones). Cost O(K b³), memory O(K b²); nothing of
size (K b)² is ever formed.

Where XLA:CPU emits small loops as one kernel (``rvplan._programs.small_loop_bytes``; the
command line and benchmarks set it), blocks with super-blocks of at most ``WRITTEN_OUT`` rows
are factorised by written-out arithmetic into the inverses W = L⁻¹ of their Cholesky factors,
and the substitutions become products with W: a loop without library calls is then one
kernel, while each LAPACK call on an 8 × 8 block costs microseconds of call overhead (K = 129
blocks of b = 4, one solve 0.62 -> 0.21 ms on a 2-core AMD EPYC; issue 19). A single solve
(``banded_solve``, the Newton step) then factorises the pentadiagonal form in its own b × b
blocks, up to ``WRITTEN_OUT`` rows each (``solve_written_out``; half the arithmetic: K = 129,
b = 4, 0.069–0.075 -> 0.031–0.037 ms inside a whole-loop kernel; 4 agents on S², b = 8, whose
super-blocks called LAPACK: the warm solve at N = 64 10.0 -> 7.8 ms, compile alike);
``banded_factor`` keeps the super-blocks (Newton–CG's preconditioner, many right-hand sides).
Batched over many small systems (Newton–CG's per-agent preconditioner, ``vmap``), the
written-out factors are faster without that setting too: each LAPACK call and each batched
dot of tiny blocks is then a loop over the batch, while written-out products are elementwise
arithmetic over it.

Tried and not kept: block cyclic reduction (odd-even elimination of the super-blocks, ⌈log₂ M⌉
levels of batched arithmetic instead of a loop over them): the preconditioner's factorisation
0.4 against the scan's 0.7 ms and a solve 0.27 against 0.28 ms (128 agents, 65 nodes of S²,
written-out scan), but its unrolled levels took Newton–CG's program from 8,176 to 13,613 StableHLO
ops and its compile from 5.3 to 8.4 s. A twisted ("burn at both ends") ``banded_solve``: the
written-out recurrences run from both ends at once (the reversed matrix's blocks as a second
chain of the same loop, (2, b, b) arrays per step), half the steps, a 2b × 2b middle system
between them (built and checked against the dense solve): 1.20× (stopping early) and 1.26× the
time of the one chain inside a kernel (the paper's example's Hessian at N = 128, K = 129, b =
4): a step of the loop costs its fused kernels, not the latency of its arithmetic, and the
two chains' step costs about twice one's.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.scipy.linalg import solve_triangular

from .._programs import SMALL_LOOP_BYTES, small_loop_bytes
from ..manifolds._numerics import UNROLLED_SUM, put, sum_last

#: the largest super-block (2b rows) factorised by written-out arithmetic; larger ones call
#: LAPACK (the written-out code grows like the block's size squared; at 8 rows, K = 129: 0.21
#: against LAPACK's 0.62 ms, compile 0.72 against 0.65 s; at 12 rows 0.41 against 0.76 ms,
#: compile 1.19 against 0.78 s)
WRITTEN_OUT = 8


def _inverse_cholesky(A):
    """W = L⁻¹ for the lower Cholesky factor L of a small SPD matrix A (s rank-one updates
    give L's columns; W's rows follow from L W = I); NaN where A is not numerically positive
    definite, as LAPACK's factor."""
    s = A.shape[-1]
    idx = jnp.arange(s)
    eye = jnp.eye(s, dtype=A.dtype)
    cols, rows = [], []
    for j in range(s):
        d = jnp.sqrt(A[j, j])
        col = jnp.where(idx >= j, A[:, j] / d, 0.0)
        A = A - col[:, None] * col[None, :]
        cols.append(col)
        row = eye[j]
        for k in range(j):
            row = row - cols[k][j] * rows[k]
        rows.append(row / d)
    return jnp.stack(rows)


def written_out_default() -> bool:
    """Whether ``written_out=None`` means written-out factors: where XLA:CPU emits the
    factorisation's loops as one kernel each (without that the written-out code is no faster
    than LAPACK's calls and compiles longer)."""
    return small_loop_bytes() >= SMALL_LOOP_BYTES


def uses_written_out(b, written_out=None) -> bool:
    """Whether blocks of size b (super-blocks of 2b rows) are factorised by written-out
    arithmetic: ``written_out`` True or False forces it or LAPACK (up to ``WRITTEN_OUT`` rows),
    None chooses (``written_out_default``)."""
    if written_out is None:
        written_out = written_out_default()
    return bool(written_out) and 2 * b <= WRITTEN_OUT


def solve_written_out(b, written_out=None) -> bool:
    """Whether ``banded_solve`` factorises blocks of size b by written-out arithmetic: in its
    pentadiagonal form the blocks themselves, up to ``WRITTEN_OUT`` rows (``uses_written_out``
    counts the super-blocks' 2b rows)."""
    if written_out is None:
        written_out = written_out_default()
    return bool(written_out) and b <= WRITTEN_OUT


def _mm(A, B, w):
    """A @ B in the factorisation's loop; where ``w`` (written-out super-blocks) as products
    and sums written out term by term, which fuse with the arithmetic around them: under
    ``vmap`` (Newton–CG's per-agent preconditioner) ``@`` is a batched dot, which XLA:CPU
    runs as a loop of tiny matrix products (128 agents, 65 nodes of S²: the factorisation
    2.3 -> 0.8 ms; in the substitutions, matrix-vector products, it gains nothing: those stay ``@``)."""
    if not w or B.ndim == 1:
        return A @ B
    out = A[..., :, 0, None] * B[..., None, 0, :]
    for k in range(1, A.shape[-1]):
        out = out + A[..., :, k, None] * B[..., None, k, :]
    return out


def _factor(A, w):
    """The factor F of an SPD super-block: W = L⁻¹ where ``w`` (written out), else L."""
    return _inverse_cholesky(A) if w else jnp.linalg.cholesky(A)


def _inv(F, B, w):
    """L⁻¹ B for the factor F of ``_factor``."""
    return _mm(F, B, w) if w else solve_triangular(F, B, lower=True)


def _inv_t(F, B, w):
    """L⁻ᵀ B for the factor F of ``_factor``."""
    return F.T @ B if w else solve_triangular(F.T, B, lower=False)


def _super_blocks(diag, sub1, sub2):
    """Block-tridiagonal form with 2b × 2b blocks (S[s] = H[super s, super s], T[s] = H[super s,
    super s − 1], T[0] = 0: the first has no predecessor); K is padded to even with identities."""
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
    return S, put(T, 0, 0.0)


def _pair_rows(rhs):
    """(K, b) right-hand side as (S, 2b) super-block rows (K padded to even with zeros)."""
    K, b = rhs.shape
    r = rhs if K % 2 == 0 else jnp.concatenate([rhs, jnp.zeros((1, b), rhs.dtype)])
    return r.reshape(-1, 2 * b)


def _super_step(F_prev, S_s, T_s, w):
    """One super-block's factor F (``_factor``'s for ``w``) and coupling C = T_s L_prev^{-T}."""
    C = _inv(F_prev, T_s.T, w).T
    return _factor(S_s - _mm(C, C.T, w), w), C


def _factor_scan(diag, sub1, sub2, w):
    """The block Cholesky factors (F, C) per super-block (F as ``_factor``'s for ``w``), in one scan
    (the first super-block's predecessor: an identity factor, with zero coupling)."""
    S, T = _super_blocks(diag, sub1, sub2)

    def step(F_prev, inp):
        F, C = _super_step(F_prev, *inp, w)
        return F, (F, C)

    _, (F, C) = jax.lax.scan(step, jnp.eye(S.shape[-1], dtype=diag.dtype), (S, T))
    return F, C


def _back(F, C, y, K, w):
    """The back substitution Lᵀ x = y of the block factors: x (K, b)."""

    def back(x_next, inp):
        F_s, C_next, y_s = inp
        x = _inv_t(F_s, y_s - C_next.T @ x_next, w)
        return x, x

    C_next = jnp.concatenate([C[1:], jnp.zeros_like(C[:1])])
    _, x = jax.lax.scan(back, jnp.zeros(y.shape[-1], y.dtype), (F, C_next, y), reverse=True)
    return x.reshape(2 * x.shape[0], -1)[:K]


def banded_factor(diag, sub1, sub2, written_out=None):
    """Block Cholesky factors of a symmetric positive-definite block-pentadiagonal H.

    Returns ``(F, C, ok)``: per super-block the factor F_s (S, 2b, 2b) of its Cholesky factor
    L_s (L_s⁻¹ up to ``WRITTEN_OUT`` rows, else L_s) and the coupling C_s = T_s L_{s−1}^{-T},
    and whether H was numerically positive definite (no NaN in the factors).
    ``banded_factor_solve`` solves with them (for many right-hand sides; one solve is
    ``banded_solve``), given the same ``written_out`` (``uses_written_out``); Newton–CG's
    per-agent preconditioner asks for written-out factors whatever the loops' setting.
    """
    F, C = _factor_scan(diag, sub1, sub2, uses_written_out(diag.shape[-1], written_out))
    return F, C, jnp.all(jnp.isfinite(F))


def banded_factor_solve(F, C, rhs, written_out=None):
    """Solve H x = rhs (K, b) with the factors of ``banded_factor`` (the same ``written_out``)."""

    w = uses_written_out(rhs.shape[-1], written_out)

    def forward(y_prev, inp):
        F_s, C_s, r_s = inp
        y = _inv(F_s, r_s - C_s @ y_prev, w)
        return y, y

    _, y = jax.lax.scan(forward, jnp.zeros(F.shape[-1], rhs.dtype), (F, C, _pair_rows(rhs)))
    return _back(F, C, y, rhs.shape[0], w)


def _until_failure(body, count, init, early):
    """Run ``body`` on (step, carry) for steps 0 … count − 1 (``early``: while its factors stay
    finite): ``body(k, carry) -> (finite, carry)``; returns (ok, carry), ok where every step's
    factors were finite. Not ``early`` the trip count is fixed: under ``vmap`` a loop whose
    condition is batched selects its whole carry, the factors of every block, at each step."""

    def step(c):
        k, ok, carry = c
        finite, carry = body(k, carry)
        return k + 1, ok & finite, carry

    go = (lambda c: (c[0] < count) & c[1]) if early else (lambda c: c[0] < count)
    _, ok, carry = jax.lax.while_loop(go, step, (0, jnp.asarray(True), init))
    return ok, carry


def _set(a, k, v):
    return jax.lax.dynamic_update_index_in_dim(a, v, k, 0)


def _super_forward(diag, sub1, sub2, r, early):
    """``_factor_scan`` with LAPACK's factors and the forward substitution (``early``: stopping at
    the first super-block whose factor is not finite): (ok, F, C, y), the factors past a failure
    left zero."""
    w = False
    S, T = _super_blocks(diag, sub1, sub2)

    def body(s, carry):
        F_prev, y_prev, Fs, Cs, ys = carry
        F, C = _super_step(F_prev, S[s], T[s], w)
        y = _inv(F, r[s] - C @ y_prev, w)
        return jnp.all(jnp.isfinite(F)), (F, y, _set(Fs, s, F), _set(Cs, s, C), _set(ys, s, y))

    b2 = S.shape[-1]
    init = (jnp.eye(b2, dtype=S.dtype), jnp.zeros(b2, r.dtype), jnp.zeros_like(S), jnp.zeros_like(S), jnp.zeros_like(r))
    ok, (_, _, F, C, y) = _until_failure(body, S.shape[0], init, early)
    return ok, F, C, y


def _penta_forward(diag, sub1, sub2, r, early):
    """The block Cholesky factorisation of the pentadiagonal H in its own b × b blocks, written
    out, with the forward substitution L y = r (``early``: stopping at the first block whose
    factor is not finite): (ok, W, L1, L2, y) with W_k = L_kk⁻¹, L1_k = L_{k,k−1}, L2_k = L_{k,k−2}:

        L2_k = H_{k,k−2} W_{k−2}ᵀ,  L1_k = (H_{k,k−1} − L2_k L1_{k−1}ᵀ) W_{k−1}ᵀ,
        W_k = chol(H_kk − L2_k L2_kᵀ − L1_k L1_kᵀ)⁻¹,  y_k = W_k (r_k − L2_k y_{k−2} − L1_k y_{k−1}).

    Half the arithmetic of the 2b × 2b super-blocks (whose coupling blocks are a quarter zero
    and whose factors' inverses half), the same number of square roots in sequence."""
    K, b, _ = diag.shape
    sub1, sub2 = put(sub1, 0, 0.0), put(sub2, slice(0, 2), 0.0)  # unused: no block before block 0, 1

    def body(k, carry):
        W1, W2, L1_prev, y1, y2, Ws, L1s, L2s, ys = carry  # W_{k−1}, W_{k−2}, L1_{k−1}, y_{k−1}, y_{k−2}
        L2 = _mm(sub2[k], W2.T, True)
        L1 = _mm(sub1[k] - _mm(L2, L1_prev.T, True), W1.T, True)
        W = _inverse_cholesky(diag[k] - _mm(L2, L2.T, True) - _mm(L1, L1.T, True))
        y = W @ (r[k] - L2 @ y2 - L1 @ y1)
        stored = tuple(_set(a, k, v) for a, v in ((Ws, W), (L1s, L1), (L2s, L2), (ys, y)))
        return jnp.all(jnp.isfinite(W)), (W, W1, L1, y, y1, *stored)

    eye, zero, z = jnp.eye(b, dtype=diag.dtype), jnp.zeros((b, b), diag.dtype), jnp.zeros(b, r.dtype)
    init = (eye, eye, zero, z, z, jnp.zeros_like(diag), jnp.zeros_like(diag), jnp.zeros_like(diag), jnp.zeros_like(r))
    ok, (*_, W, L1, L2, y) = _until_failure(body, K, init, early)
    return ok, W, L1, L2, y


def _penta_back(W, L1, L2, y):
    """The back substitution Lᵀ x = y of ``_penta_forward``'s factors: x_k = W_kᵀ (y_k −
    L1_{k+1}ᵀ x_{k+1} − L2_{k+2}ᵀ x_{k+2})."""
    L1_next = jnp.concatenate([L1[1:], jnp.zeros_like(L1[:1])])
    L2_next = jnp.concatenate([L2[2:], jnp.zeros_like(L2[:2])])

    def back(carry, inp):
        x1, x2 = carry
        W_k, A1, A2, y_k = inp
        x = W_k.T @ (y_k - A1.T @ x1 - A2.T @ x2)
        return (x, x1), x

    z = jnp.zeros(y.shape[-1], y.dtype)
    _, x = jax.lax.scan(back, (z, z), (W, L1_next, L2_next, y), reverse=True)
    return x


def banded_solve(diag, sub1, sub2, rhs, written_out=None, early=False):
    """Solve H x = rhs for a symmetric positive-definite block-pentadiagonal H.

    Written out (``solve_written_out``): the pentadiagonal factorisation in b × b blocks
    (``_penta_forward``; K = 129 blocks of b = 4, one solve inside a whole-loop kernel 0.069 -
    0.075 ms with the 8 × 8 super-blocks, 0.031 - 0.037 ms so, on a 2-core AMD EPYC); with
    LAPACK the super-blocks (half the library calls). Either way the factorisation and the
    forward substitution run in one loop (the right-hand side is known when the factors are
    formed), with ``early`` stopping at the first block that fails to factorise (the damped
    Newton's ladder: 4 of the paper's example's 13 factorisations at N = 128 fail, near the
    middle; not under ``vmap``, where the loop would select all its factors at every step),
    then the back substitution, only where none failed: two sequential loops, not three
    (measured in one process, alternating, with LAPACK's factors: K = 129 blocks of b = 4,
    0.515 -> 0.490 ms).

    Args:
      diag, sub1, sub2: (K, b, b) blocks as in the module docstring.
      rhs: (K, b).
      written_out: the factors' kind, as ``banded_factor``'s.
      early: stop the factorisation at its first failure (for a caller that is not vmapped).

    Returns:
      ``(x, ok)``: the solution (K, b) and whether H was numerically positive definite
      (the factorisation produced no NaN). Where ``ok`` is False, x is meaningless.
    """
    K = rhs.shape[0]
    if solve_written_out(diag.shape[-1], written_out):
        ok, W, L1, L2, y = _penta_forward(diag, sub1, sub2, rhs, early)
        back = lambda: _penta_back(W, L1, L2, y)  # noqa: E731
    else:
        ok, F, C, y = _super_forward(diag, sub1, sub2, _pair_rows(rhs), early)
        back = lambda: _back(F, C, y, K, False)  # noqa: E731
    x = jax.lax.cond(ok, back, lambda: jnp.zeros_like(rhs))
    return x, ok & jnp.all(jnp.isfinite(x))


def _mv(A, x):
    """A x over the last axes of (K, b, b) and (K, b): products summed term by term
    (``sum_last``) up to ``UNROLLED_SUM`` columns (under ``vmap`` an einsum is a batched dot of
    tiny blocks, which XLA:CPU runs as a loop of them: Newton–CG's Hessian product, 128 agents,
    65 nodes of S², 0.26 -> 0.08 ms), else an einsum."""
    if A.shape[-1] > UNROLLED_SUM:
        return jnp.einsum("kij,kj->ki", A, x)
    return sum_last(A * x[:, None, :])


def banded_matvec(diag, sub1, sub2, x):
    """H x for the block-pentadiagonal H (Newton–CG's Hessian products, model decreases, tests)."""
    T = lambda a: jnp.swapaxes(a, 1, 2)  # noqa: E731
    out = _mv(diag, x)
    out = put(out, slice(1, None), _mv(sub1[1:], x[:-1]), add=True)
    out = put(out, slice(None, -1), _mv(T(sub1[1:]), x[1:]), add=True)
    out = put(out, slice(2, None), _mv(sub2[2:], x[:-2]), add=True)
    out = put(out, slice(None, -2), _mv(T(sub2[2:]), x[2:]), add=True)
    return out


@jax.jit
def banded_to_dense(diag, sub1, sub2):
    """The dense matrix (for tests and small problems only; one program: op by op its index
    updates compiled a kernel each)."""
    K, b, _ = diag.shape
    H = jnp.zeros((K, b, K, b), diag.dtype)
    k = jnp.arange(K)
    H = H.at[k, :, k, :].set(diag)
    H = H.at[k[1:], :, k[:-1], :].set(sub1[1:])
    H = H.at[k[:-1], :, k[1:], :].set(jnp.swapaxes(sub1[1:], 1, 2))
    H = H.at[k[2:], :, k[:-2], :].set(sub2[2:])
    H = H.at[k[:-2], :, k[2:], :].set(jnp.swapaxes(sub2[2:], 1, 2))
    return H.reshape(K * b, K * b)
