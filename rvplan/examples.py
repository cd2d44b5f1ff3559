"""The paper's examples (section IV) on concrete data; the paper itself gives none."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .manifolds import SE2, Sphere
from .potentials import Cap, Collision, Disk
from .problem import Agent, Problem
from .sets import Circle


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


#: the SE(2) example's obstacles: (centre, radius)
SE2_DISKS = (((-1.6, 0.55), 0.45), ((-1.3, -0.9), 0.4), ((0.6, 0.1), 0.35))


def se2_example(steps=64, case=3, horizon=5.0, tau=0.1, sigma=0.1, agent_radius=0.15, kappa=0.1):
    """Three planar rigid bodies (m = 2, J = 0.5) crossing a field of disks to a circle.

    The bodies start on the left, one above the other, heading east with speed 1 and
    spinning (θ̇ = 0.6, −0.4, 0.3; on the paper's flat SE(2) the heading evolves on its own);
    the end set is S¹ × {‖q − c‖ = 0.9}, c = (2.5, 0) (the paper's SE(2) setting).
    ``case=3`` leaves the end position on the circle and the end velocity in T S free;
    ``case=1`` fixes the end poses at circle angles 150°, 180°, 210° with the heading
    along the circle's inward normal. The straight (geodesic) start of every body runs
    through a disk (paper's V = τ/(‖q − p‖² − (d + r)²), agent radius d = 0.15), and the
    bodies would collide near the circle (σ/(‖q_i − q_j‖² − 4d²)), so the barriers shape the
    solution.
    """
    if case not in (1, 3):
        raise ValueError(f"case: the SE(2) example has cases 1 and 3, got {case!r}")
    M = SE2(mass=2.0, inertia=0.5)
    centre, radius = jnp.array([2.5, 0.0]), 0.9
    S = Circle(centre, radius)
    agents = []
    for i, y in enumerate((0.8, -0.1, -1.0)):
        start = jnp.array([-4.0, y, 0.0])
        v0 = jnp.array([1.0, 0.0, (0.6, -0.4, 0.3)[i]])
        if case == 3:
            agents.append(Agent(start=start, start_velocity=v0, end_set=S))
        else:
            ang = np.pi * (150.0 + 30.0 * i) / 180.0
            end = jnp.array([centre[0] + radius * np.cos(ang), centre[1] + radius * np.sin(ang), ang - np.pi])
            agents.append(Agent(start=start, start_velocity=v0, end=end, end_set=S))
    disks = [Disk(jnp.array(c), r, tau=tau, agent_radius=agent_radius) for c, r in SE2_DISKS]
    return Problem(
        M,
        agents,
        horizon=horizon,
        steps=steps,
        kappa=kappa,
        obstacles=disks,
        collision=Collision(sigma=sigma, radius=agent_radius),
    )


def ring_example(n_agents=8, steps=64, horizon=4.0, tau=0.1, sigma=0.01, sweep=np.pi / 2, colatitudes=(1.1, 1.3)):
    """Counter-rotating rings of agents on S² around a polar cap (many-agent benchmarks).

    Agents alternate between two rings: the even ones start on colatitude
    ``colatitudes[0]`` and fly ``sweep`` east, the odd ones on ``colatitudes[1]`` and fly
    ``sweep`` west, all rest to rest (case 2) in time ``horizon``; start longitudes are
    spread evenly, so every agent of one ring passes agents of the other. The great circles
    between start and end bend towards the pole, where the cap of geodesic radius π/4 (the
    paper's τ/(θ − π/4)²) pushes them back; pairs repel by σ/d².
    """
    if int(n_agents) != n_agents or n_agents < 1:
        raise ValueError(f"n_agents: must be a positive integer, got {n_agents!r}")
    agents = []
    for i in range(int(n_agents)):
        lon = 2 * np.pi * i / n_agents
        colat, direction = (colatitudes[0], 1.0) if i % 2 == 0 else (colatitudes[1], -1.0)
        agents.append(
            Agent(
                start=sphere_point(colat, lon),
                start_velocity=jnp.zeros(3),
                end=sphere_point(colat, lon + direction * sweep),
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
        collision=Collision(sigma=sigma) if n_agents > 1 else None,
    )
