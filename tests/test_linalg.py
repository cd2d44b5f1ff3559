"""The block-banded Cholesky solves against numpy's dense solve."""

import jax.numpy as jnp
import numpy as np
import pytest

from rvplan.solvers.linalg import banded_factor, banded_factor_solve, banded_matvec, banded_solve, banded_to_dense


def random_banded(K, b, seed):
    """A random symmetric positive-definite block-pentadiagonal matrix (diag, sub1, sub2)."""
    rng = np.random.default_rng(seed)
    sub1, sub2 = rng.normal(size=(K, b, b)), rng.normal(size=(K, b, b))
    sub1[0], sub2[:2] = 0.0, 0.0
    diag = rng.normal(size=(K, b, b))
    diag = diag + np.swapaxes(diag, 1, 2) + 12.0 * b * np.eye(b)  # diagonally dominant
    return jnp.asarray(diag), jnp.asarray(sub1), jnp.asarray(sub2)


@pytest.mark.parametrize("K, b", [(7, 2), (8, 3), (2, 4), (1, 2)])
def test_banded_solves_match_the_dense_solve(K, b):
    H = random_banded(K, b, seed=K * 10 + b)
    dense = np.asarray(banded_to_dense(*H))
    assert np.allclose(dense, dense.T)
    rhs = np.random.default_rng(0).normal(size=(K, b))
    exact = np.linalg.solve(dense, rhs.ravel()).reshape(K, b)
    x, ok = banded_solve(*H, jnp.asarray(rhs))
    assert bool(ok)
    np.testing.assert_allclose(np.asarray(x), exact, rtol=1e-12, atol=1e-12)
    L, C, ok_f = banded_factor(*H)
    assert bool(ok_f)
    np.testing.assert_allclose(np.asarray(banded_factor_solve(L, C, jnp.asarray(rhs))), exact, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(banded_matvec(*H, x)), rhs, rtol=1e-11, atol=1e-11)


def test_an_indefinite_matrix_is_reported_not_solved():
    diag, sub1, sub2 = random_banded(6, 2, seed=3)
    diag = diag.at[4].set(-diag[4])  # a negative diagonal block: not positive definite
    _, ok = banded_solve(diag, sub1, sub2, jnp.ones((6, 2)))
    assert not bool(ok)
    assert not bool(banded_factor(diag, sub1, sub2)[2])
