"""Attitude keep-out cones on SO(3) (issue 21): the boresight kept away from the sun along
every segment, checked against an independent reference (scipy's rotations)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import rvplan as rv
from rvplan.clearance import segments_clear
from rvplan.manifolds.so3 import rotation_exp

SUN = np.array([np.cos(1.0), np.sin(1.0), 0.0])
BORESIGHT = np.array([1.0, 0.0, 0.0])
HALF_ANGLE = 0.3


def reorientation(N, obstacles=True):
    """A rest-to-rest turn by 2 rad about z: the free optimum turns the boresight e_x through
    the sun direction at 1 rad in the xy-plane."""
    RT = rotation_exp(jnp.array([0.0, 0.0, 2.0]))
    agent = rv.Agent(start=jnp.eye(3), start_velocity=jnp.zeros((3, 3)), end=RT, end_velocity=jnp.zeros((3, 3)))
    cone = rv.Cone(jnp.asarray(BORESIGHT), jnp.asarray(SUN), HALF_ANGLE, 1e-3)
    return rv.Problem(rv.SO3(), [agent], horizon=1.0, steps=N, obstacles=[cone] if obstacles else [])


def sun_angles(path, samples=64):
    """∠(R b, s) at ``samples`` points of every geodesic segment R_k Exp(s log(R_kᵀ R_{k+1}))."""
    P = np.asarray(path)[0]
    out = []
    for k in range(len(P) - 1):
        rel = Rotation.from_matrix(P[k].T @ P[k + 1]).as_rotvec()
        R = P[k] @ Rotation.from_rotvec(np.linspace(0.0, 1.0, samples)[:, None] * rel).as_matrix()
        out.append(np.arccos(np.clip((R @ BORESIGHT) @ SUN, -1.0, 1.0)))
    return np.concatenate(out)


@pytest.mark.study
def test_a_reorientation_keeps_the_boresight_out_of_the_sun_cone():
    prob = reorientation(16)
    # the free optimum (κ = 0, rest to rest about one axis): the angle a cubic 2(3s² − 2s³)
    s = np.asarray(prob.times)
    free = jnp.stack([rotation_exp(jnp.array([0.0, 0.0, 2.0 * (3 * t**2 - 2 * t**3)])) for t in s])[None]
    assert np.min(sun_angles(free)) < 1e-6  # straight through the sun
    assert rv.clearance(prob, free).verdict == "crossing"
    sol = rv.solve(prob)  # the start: a detour that pitches the boresight out of the xy-plane
    assert sol.converged, sol.status
    cert = rv.clearance(prob, sol.path)
    assert cert.verdict == "proven clear", cert
    angles = sun_angles(sol.path)
    assert np.min(angles) > HALF_ANGLE  # scipy's rotations, 64 points per segment
    assert np.min(angles) < HALF_ANGLE + 0.05  # the cone is what shapes the turn
    assert cert.obstacle == pytest.approx(np.min(angles) - HALF_ANGLE, abs=1e-4)
    assert float(sol.energy) > float(rv.energy(reorientation(16, obstacles=False), free))


def test_cone_gap_is_lipschitz_in_the_rotation_angle_and_finite_at_its_axis():
    prob = reorientation(8)
    (cone,) = prob.obstacles
    M = prob.manifold
    key = jax.random.PRNGKey(3)
    X = jax.vmap(M.random_point)(jax.random.split(key, 64))
    Y = jax.vmap(lambda x, k: M.exp(x, 0.7 * M.random_tangent(k, x)))(X, jax.random.split(jax.random.PRNGKey(4), 64))
    gap = jax.vmap(lambda x: cone.lipschitz_gap(M, x))
    assert np.all(np.abs(np.asarray(gap(X) - gap(Y))) <= np.asarray(jax.vmap(M.dist)(X, Y)) + 1e-12)
    # the boresight on the sun (inside, gap −α) and opposite it (gap π − α): finite values
    # and gradients
    on = jnp.asarray(Rotation.from_rotvec([0.0, 0.0, 1.0]).as_matrix())  # R e_x = s
    off = jnp.asarray(Rotation.from_rotvec([0.0, 0.0, 1.0 + np.pi]).as_matrix())
    for R, value in ((on, -HALF_ANGLE), (off, np.pi - HALF_ANGLE)):
        assert float(cone.clearance(M, R)) == pytest.approx(value, abs=1e-7)
        assert np.all(np.isfinite(np.asarray(jax.grad(lambda r: cone.clearance(M, r))(R))))
    # a path whose segment turns the boresight through the sun between two clear nodes
    path = jnp.stack([rotation_exp(jnp.array([0.0, 0.0, a])) for a in (0.0, 0.5, 1.5, 1.8, 2.0)])[None]
    short = rv.Problem(M, [rv.Agent(start=jnp.eye(3), start_velocity=jnp.zeros((3, 3)), end=path[0, -1],
                                    end_velocity=jnp.zeros((3, 3)))], 1.0, 4, obstacles=[cone])  # fmt: skip
    assert not bool(jax.jit(segments_clear)(short, path))


def test_cones_are_validated():
    base = dict(start=jnp.eye(3), start_velocity=jnp.zeros((3, 3)), end=rotation_exp(jnp.array([0.0, 0.0, 2.0])),
                end_velocity=jnp.zeros((3, 3)))  # fmt: skip
    a = rv.Agent(**base)
    with pytest.raises(ValueError, match=r"obstacles\[0\]\.boresight: must be a unit vector"):
        rv.Problem(rv.SO3(), [a], 1.0, 8, obstacles=[rv.Cone(jnp.array([2.0, 0.0, 0.0]), jnp.asarray(SUN), 0.3, 1e-3)])
    with pytest.raises(ValueError, match=r"obstacles\[0\]\.half_angle"):
        rv.Problem(rv.SO3(), [a], 1.0, 8, obstacles=[rv.Cone(jnp.asarray(BORESIGHT), jnp.asarray(SUN), 4.0, 1e-3)])
    with pytest.raises(ValueError, match="Cone needs SO3"):
        rv.Problem(rv.Sphere(2), [rv.Agent(start=jnp.array([1.0, 0, 0]), start_velocity=jnp.zeros(3),
                                           end=jnp.array([0, 1.0, 0]), end_velocity=jnp.zeros(3))], 1.0, 8,
                   obstacles=[rv.Cone(jnp.asarray(BORESIGHT), jnp.asarray(SUN), 0.3, 1e-3)])  # fmt: skip
    with pytest.raises(ValueError, match=r"agents\[0\]\.start: inside obstacles\[0\]"):
        rv.Problem(
            rv.SO3(), [a], 1.0, 8, obstacles=[rv.Cone(jnp.asarray(BORESIGHT), jnp.asarray(BORESIGHT), 0.3, 1e-3)]
        )
