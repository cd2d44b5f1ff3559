"""The paper's examples (section IV) on concrete data; the paper itself gives none."""

from __future__ import annotations

import numpy as np

from .manifolds import SE2, Euclidean, Sphere
from .potentials import Cap, Collision, Disk
from .problem import Agent, Problem
from .sets import Circle


def sphere_point(colatitude, longitude):
    """Point of S² at the given colatitude (from the north pole e_z) and longitude."""
    return np.stack(
        [np.sin(colatitude) * np.cos(longitude), np.sin(colatitude) * np.sin(longitude), np.cos(colatitude)], -1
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
                start_velocity=np.zeros(3),
                end=sphere_point(colatitude, lon + np.pi),
                end_velocity=np.zeros(3),
            )
        )
    return Problem(
        Sphere(2),
        agents,
        horizon=horizon,
        steps=steps,
        kappa=0.0,
        obstacles=[Cap(np.array([0.0, 0.0, 1.0]), np.pi / 4, tau)],
        collision=Collision(sigma=sigma),
    )


def passing_example(
    steps=128, horizon=1.0, kappa=0.1, sigma=0.5, tau=1e-3, cap_radius=np.pi / 5,
    colatitudes=(np.pi / 3, np.pi / 3 + 0.15), sweep=0.9 * np.pi,
):  # fmt: skip
    """Two agents pass each other beside a polar cap (case 2: rest to rest).

    Agent 0 flies ``sweep`` east along colatitude ``colatitudes[0]``, agent 1 the same
    longitudes west along ``colatitudes[1]``; the great circles between their ends bend
    towards the pole, where the cap (geodesic radius ``cap_radius``, the paper's τ/(θ − r)²)
    pushes them back, and they pass each other 0.15 rad apart (collision σ/d²). From their
    latitude circles (``latitude_start``) the barriers are felt from the first iteration on:
    the benchmarks' "hard start".
    """
    agents = []
    for colat, (lon0, lon1) in zip(colatitudes, ((0.0, sweep), (sweep, 0.0))):
        agents.append(
            Agent(start=sphere_point(colat, lon0), start_velocity=np.zeros(3), end=sphere_point(colat, lon1),
                  end_velocity=np.zeros(3))
        )  # fmt: skip
    return Problem(
        Sphere(2),
        agents,
        horizon=horizon,
        steps=steps,
        kappa=kappa,
        obstacles=[Cap(np.array([0.0, 0.0, 1.0]), cap_radius, tau)],
        collision=Collision(sigma=sigma),
    )


def moving_disk_example(steps=64, horizon=1.0, tau=0.1, kappa=0.1, speed=1.0):
    """Two agents in the plane passing each other 0.35 apart at unit speed (case 2), and a
    disk of radius 0.1 that moves across both lanes at ``speed`` from (0.5, −0.6): standing
    still there it would barely touch them; moving, it reaches the lower lane at t ≈ 0.6,
    where agent 1 is then, and the upper one at t ≈ 0.95, after agent 2 has passed (issue 21's
    moving obstacle)."""
    agents = [
        Agent(start=np.array([0.0, 0.0]), start_velocity=np.array([1.0, 0.0]),
              end=np.array([1.0, 0.0]), end_velocity=np.array([1.0, 0.0])),
        Agent(start=np.array([1.0, 0.35]), start_velocity=np.array([-1.0, 0.0]),
              end=np.array([0.0, 0.35]), end_velocity=np.array([-1.0, 0.0])),
    ]  # fmt: skip
    disk = Disk(np.array([0.5, -0.6]), 0.1, tau, velocity=np.array([0.0, speed]))
    return Problem(Euclidean(2), agents, horizon=horizon, steps=steps, kappa=kappa, obstacles=[disk],
                   collision=Collision(sigma=0.01, radius=0.03))  # fmt: skip


def latitude_start(prob) -> np.ndarray:
    """Every agent along its own latitude circle at constant speed, from its start to its end
    (the shorter way round): a path shaped like ``sol.path``, for ``rv.solve(prob, init=...)``."""
    X0, XN = np.asarray(prob.start), np.asarray(prob.end)
    s = np.linspace(0.0, 1.0, prob.steps + 1)[:, None]
    paths = []
    for a, b in zip(X0, XN):
        colat = np.arccos(np.clip(a[2], -1.0, 1.0))
        lon0, lon1 = np.arctan2(a[1], a[0]), np.arctan2(b[1], b[0])
        lon1 = lon0 + (lon1 - lon0 + np.pi) % (2 * np.pi) - np.pi
        lon = lon0 + s[:, 0] * (lon1 - lon0)
        paths.append(np.stack([np.sin(colat) * np.cos(lon), np.sin(colat) * np.sin(lon), np.full_like(lon, a[2])], -1))
    path = np.stack(paths)
    path[:, 0], path[:, -1] = X0, XN
    return path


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
    centre, radius = np.array([2.5, 0.0]), 0.9
    S = Circle(centre, radius)
    agents = []
    for i, y in enumerate((0.8, -0.1, -1.0)):
        start = np.array([-4.0, y, 0.0])
        v0 = np.array([1.0, 0.0, (0.6, -0.4, 0.3)[i]])
        if case == 3:
            agents.append(Agent(start=start, start_velocity=v0, end_set=S))
        else:
            ang = np.pi * (150.0 + 30.0 * i) / 180.0
            end = np.array([centre[0] + radius * np.cos(ang), centre[1] + radius * np.sin(ang), ang - np.pi])
            agents.append(Agent(start=start, start_velocity=v0, end=end, end_set=S))
    disks = [Disk(np.array(c), r, tau=tau, agent_radius=agent_radius) for c, r in SE2_DISKS]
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
                start_velocity=np.zeros(3),
                end=sphere_point(colat, lon + direction * sweep),
                end_velocity=np.zeros(3),
            )
        )
    return Problem(
        Sphere(2),
        agents,
        horizon=horizon,
        steps=steps,
        kappa=0.0,
        obstacles=[Cap(np.array([0.0, 0.0, 1.0]), np.pi / 4, tau)],
        collision=Collision(sigma=sigma) if n_agents > 1 else None,
    )


def dense_rings_example(
    n_agents=128, steps=64, travel=1.5, cutoff=0.3, gap=0.05, sigma=0.05, tau=1e-3, kappa=0.1, cap_radius=np.pi / 5
):  # fmt: skip
    """Two counter-rotating rings of agents around a polar cap that really interact (dense).

    ``n_agents // 2`` agents per ring, on colatitudes π/3 − ``gap`` and π/3 + ``gap``, evenly
    spaced in longitude (the second ring offset by half a spacing); every agent flies
    ``travel`` spacings of longitude (east on the first ring, west on the second) from rest
    to rest in time 1 (case 2), so that it passes about 2 · travel agents of the other ring
    and keeps its own ring's neighbours at one spacing. The great circles between start and
    end bend towards the pole, where the cap of geodesic radius ``cap_radius`` (the paper's
    τ/(θ − r)²) pushes them back; pairs repel by σ/d², cut off C² at ``cutoff``. Issue 20's
    scenarios: 8 … 128 agents travelling 1.5 spacings with cutoff 0.3 (128 agents: about 12
    partners within reach at every node, 0.15 rad of travel), and 1,024 travelling those
    0.15 rad (``travel=0.15 / (2π / 512)``, 12 spacings) with cutoff 0.15 (about 48
    partners). Start the solver from ``latitude_start``.
    """
    if int(n_agents) != n_agents or n_agents < 2 or n_agents % 2:
        raise ValueError(f"n_agents: must be an even integer >= 2, got {n_agents!r}")
    per = int(n_agents) // 2
    spacing = 2 * np.pi / per
    agents = []
    for ring, (colat, direction) in enumerate(((np.pi / 3 - gap, 1.0), (np.pi / 3 + gap, -1.0))):
        for i in range(per):
            lon = spacing * (i + 0.5 * ring)
            agents.append(
                Agent(start=sphere_point(colat, lon), start_velocity=np.zeros(3),
                      end=sphere_point(colat, lon + direction * travel * spacing), end_velocity=np.zeros(3))
            )  # fmt: skip
    return Problem(
        Sphere(2),
        agents,
        horizon=1.0,
        steps=steps,
        kappa=kappa,
        obstacles=[Cap(np.array([0.0, 0.0, 1.0]), cap_radius, tau)],
        collision=Collision(sigma=sigma, cutoff=cutoff),
    )


def alternating_start(prob, amplitude=0.03) -> np.ndarray:
    """``latitude_start`` of a ``dense_rings_example`` problem with its symmetry broken: every
    other agent of each ring bent out by ``amplitude`` · sin(π t / T) rad of colatitude, the
    first ring's towards the pole, the second's towards the equator — the pattern the minimum
    has (notebook 06: every other agent swings out, the others stay near their circles).

    From the latitude circles themselves the solver must break that symmetry on its own, and
    on 1,024 agents it does so ring segment by ring segment: 200 Newton–CG iterations leave
    J_h at 90,308 and falling by ~10 per iteration; from this start the same solve converges
    (151 iterations, J_h = 82,329, certified). Agents are taken in ``dense_rings_example``'s
    order (the first half is the first ring).
    """
    if not isinstance(prob.manifold, Sphere) or prob.manifold.dim != 2 or prob.n_agents % 2:
        raise ValueError(
            f"prob: alternating_start needs dense_rings_example's two rings on S², got {prob.n_agents} agents "
            f"on {prob.manifold!r}"
        )
    path = latitude_start(prob)
    per = prob.n_agents // 2
    bump = float(amplitude) * np.sin(np.pi * np.linspace(0.0, 1.0, prob.steps + 1)[1:-1])
    for i in range(prob.n_agents):
        ring, j = divmod(i, per)
        if j % 2:
            continue
        x = path[i, 1:-1]  # the interior nodes: the ends stay exactly the problem's
        colat = np.arccos(np.clip(x[:, 2], -1.0, 1.0)) + (-bump if ring == 0 else bump)
        path[i, 1:-1] = sphere_point(colat, np.arctan2(x[:, 1], x[:, 0]))
    return path


#: no-fly zones of ``flights_example``: (colatitude, longitude, geodesic radius), radians
NO_FLY = (
    (0.55, 0.3, 0.2),
    (1.2, 1.9, 0.25),
    (1.6, -0.6, 0.18),
    (2.1, 2.8, 0.22),
    (0.9, -2.2, 0.2),
    (2.5, -1.4, 0.2),
    (1.4, 0.9, 0.15),
    (1.9, -2.9, 0.17),
)


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def flights_example(
    n_agents=1024,
    steps=64,
    horizon=1.0,
    seed=0,
    lengths=(0.3, 0.8),
    radius=0.005,
    sigma=1e-5,
    cutoff=0.08,
    tau=1e-4,
    zone_cutoff=0.1,
):
    """Flights between random cities over the globe, avoiding no-fly caps and each other.

    ``n_agents`` flights on S² (unit sphere, time unit = the horizon): each starts at a random
    city outside the no-fly zones (``NO_FLY``, with 0.08 rad to spare) and flies a great-circle
    distance drawn from ``lengths`` to its destination, entering and leaving at cruise
    speed along its great circle (case 2: fixed end position and velocity). The great-circle
    flight plan is drawn conflict-free: no route enters a zone and no two flights come
    within 4·radius of each other at the same time; routes do pass zones and other flights
    within the potentials' influence distances, and the planner bends and spaces them.
    Zones: the paper's cap potential τ/(θ − r)² cut off C² at ``zone_cutoff`` from the edge;
    aircraft: radius ``radius`` (a pair closer than 2·radius is a collision; 2·radius is
    about one time step of flight at the default speeds and N = 64; the certificate checks
    the segments between nodes) and the collision potential σ/(d² − 4·radius²) cut off at
    d = ``cutoff``. The defaults (regional flights of 0.3–0.8 rad ≈ 1,900–5,100 km,
    radius 0.005 rad ≈ 32 km) let a random conflict-free plan of 1,024 flights be drawn in
    seconds: the conflict rate per pair grows with flight length and radius, and rejection
    sampling slows sharply near the packing limit (at 0.5–1.2 rad and radius 0.01, 512
    flights already took 20,000 draws). Everything the planner does beyond the great circles
    comes from these potentials. Deterministic in
    ``seed``.
    """
    if int(n_agents) != n_agents or n_agents < 1:
        raise ValueError(f"n_agents: must be a positive integer, got {n_agents!r}")
    rng = np.random.default_rng(seed)
    zones = np.array([np.asarray(sphere_point(c, lon)) for c, lon, _ in NO_FLY])
    zone_r = np.array([r for _, _, r in NO_FLY])
    s = np.linspace(0.0, 1.0, 4 * steps + 1)

    def free(points, margin):
        ang = np.arccos(np.clip(points @ zones.T, -1.0, 1.0))
        return np.all(ang > zone_r + margin, axis=-1)

    starts, ends, v0s, vTs = [], [], [], []
    routes = np.empty((int(n_agents), s.size, 3))
    mids, halves = np.empty((int(n_agents), 3)), np.empty(int(n_agents))
    while len(starts) < n_agents:
        k = len(starts)
        x0 = _unit(rng.normal(size=3))
        u = _unit(np.cross(x0, rng.normal(size=3)))  # a random direction tangent at x0
        L = rng.uniform(*lengths)
        route = np.cos(L * s)[:, None] * x0 + np.sin(L * s)[:, None] * u
        xT = route[-1]
        if not (free(x0[None], 0.08)[0] and free(xT[None], 0.08)[0]):
            continue
        if not free(route, 0.01).all():
            continue
        # only routes whose midpoints are close enough can come within 4·radius of this one
        near = np.arccos(np.clip(mids[:k] @ route[s.size // 2], -1.0, 1.0)) < halves[:k] + L / 2 + 4 * radius
        if near.any() and np.min(np.linalg.norm(routes[:k][near] - route[None], axis=-1)) < 4 * radius:
            continue
        routes[k], mids[k], halves[k] = route, route[s.size // 2], L / 2
        starts.append(x0)
        ends.append(xT)
        v0s.append(L / horizon * u)
        vTs.append(L / horizon * (-np.sin(L) * x0 + np.cos(L) * u))
    agents = [Agent(start=a, start_velocity=b, end=c, end_velocity=d) for a, b, c, d in zip(starts, v0s, ends, vTs)]
    caps = [Cap(np.asarray(z), r, tau, cutoff=zone_cutoff) for z, r in zip(zones, zone_r)]
    return Problem(
        Sphere(2),
        agents,
        horizon=horizon,
        steps=steps,
        kappa=0.0,
        obstacles=caps,
        collision=Collision(sigma=sigma, radius=radius, cutoff=cutoff) if n_agents > 1 else None,
    )
