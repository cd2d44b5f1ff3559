"""The paper's examples (section IV) on concrete data; the paper itself gives none."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .manifolds import Sphere
from .potentials import Cap, Collision
from .problem import Agent, Problem


def sphere_point(colatitude, longitude):
    """Point of S² at the given colatitude (from the north pole e_z) and longitude."""
    return jnp.array(
        [np.sin(colatitude) * np.cos(longitude), np.sin(colatitude) * np.sin(longitude), np.cos(colatitude)]
    )


def sphere_example(steps=64, horizon=4.0, tau=1.0, sigma=0.5, colatitude=2 * np.pi / 5):
    """Two agents on S² with κ = 0 (case 2: rest to rest).

    Agent i starts at longitude iπ/2 and must reach the antipodal longitude on the same
    colatitude: both geodesics run through the north pole at t = T/2, inside the polar cap
    of geodesic radius π/4 (paper's V = τ/(θ − π/4)², τ = 1) and into each other (paper's
    collision σ/d², σ = ½, geodesic d). The barriers therefore decide the solution.
    """
    agents = []
    for i in range(2):
        lon = i * np.pi / 2
        agents.append(
            Agent(
                start=sphere_point(colatitude, lon),
                start_velocity=jnp.zeros(3),
                end=sphere_point(colatitude, lon + np.pi),
                end_velocity=jnp.zeros(3),
            )
        )
    return Problem(
        Sphere(2),
        agents,
        horizon=horizon,
        steps=steps,
        kappa=0.0,
        obstacles=[Cap(jnp.array([0.0, 0.0, 1.0]), np.pi / 4, tau)],
        collision=Collision(sigma=sigma),
    )
