"""The certificate and the segment test (``rvplan.clearance``), checked against geometry
written here: straight segments and slerps in numpy, exact distances of a segment to a disk."""

import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rvplan as rv
from rvplan.clearance import clearance_profile, clearances, segments_clear, segments_settled
from rvplan.examples import sphere_example, sphere_point
from rvplan.starts import geodesic_start


def slerp(x, y, s):
    """Points of the great-circle arc x → y at fractions s (numpy, independent of rvplan)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    theta = np.arccos(np.clip(x @ y, -1.0, 1.0))
    s = np.asarray(s, float)[:, None]
    if theta < 1e-12:
        return np.broadcast_to(x, (len(s), 3))
    return (np.sin((1 - s) * theta) * x + np.sin(s * theta) * y) / np.sin(theta)


def plane_segment_distance(p, q, c):
    """Exact distance from the point c to the straight segment p → q (the plane, ℝ³)."""
    p, q, c = (np.asarray(a, float) for a in (p, q, c))
    d = q - p
    t = np.clip(np.dot(c - p, d) / max(np.dot(d, d), 1e-300), 0.0, 1.0)
    return float(np.linalg.norm(p + t * d - c))


def one_agent(M, start, end, **kw):
    z = jnp.zeros(M.point_shape)
    agent = rv.Agent(start=jnp.asarray(start), start_velocity=z, end=jnp.asarray(end), end_velocity=z)
    return rv.Problem(M, [agent], horizon=1.0, steps=kw.pop("steps", 4), **kw)


# -- a cap, a disk, a pair crossed between the samples -------------------------------------


def test_a_thin_cap_crossed_between_the_samples_is_caught():
    """A cap of radius 4e-4 sits on a segment between two of its 16 samples: the samples all
    clear it, the proof finds the crossing."""
    cap = rv.Cap(sphere_point(np.pi / 2, 0.0009), 0.0004, 1e-6)
    prob = one_agent(rv.Sphere(2), sphere_point(np.pi / 2, -1.0), sphere_point(np.pi / 2, 1.0), obstacles=[cap])
    path = jnp.stack([sphere_point(np.pi / 2, t) for t in np.linspace(-1.0, 1.0, 5)])[None]
    centre = np.asarray(cap.center)
    samples = np.concatenate([slerp(path[0, k], path[0, k + 1], np.linspace(0, 1, 16)) for k in range(4)])
    assert np.min(np.arccos(np.clip(samples @ centre, -1, 1))) > 0.0004  # 16 samples see nothing
    c = rv.clearance(prob, path)
    assert c.verdict == "crossing" and not c.feasible and c.obstacle < 0
    assert c.obstacle_at[:2] == (0, 2)


@pytest.mark.parametrize("M", [rv.Euclidean(2), rv.SE2(mass=2.0, inertia=0.5)], ids=repr)
def test_a_thin_disk_crossed_between_the_samples_is_caught(M):
    pad = (0.0,) * (M.point_shape[0] - 2)
    disk = rv.Disk(jnp.array([0.031, 0.0]), 0.01, tau=1e-6)  # between samples 0 and 1/15 of segment 2
    prob = one_agent(M, jnp.array([-2.0, 0.0, *pad]), jnp.array([2.0, 0.0, *pad]), obstacles=[disk])
    path = jnp.stack([jnp.array([x, 0.0, *pad]) for x in np.linspace(-2.0, 2.0, 5)])[None]
    xs = np.concatenate([np.linspace(a, a + 1.0, 16) for a in (-2.0, -1.0, 0.0, 1.0)])
    assert np.min(np.abs(xs - 0.031)) > 0.01  # every sample is outside the disk
    c = rv.clearance(prob, path)
    assert c.verdict == "crossing" and not c.feasible


def test_a_fast_pair_crossing_between_the_samples_is_caught():
    """Two agents pass each other 1e-3 apart at fraction 3/4 of segment 1 (not a sample):
    collision radius 0.01."""
    M = rv.Euclidean(2)
    a = np.stack([np.linspace(-1.75, 2.25, 5), np.zeros(5)], -1)
    b = np.stack([np.linspace(1.75, -2.25, 5), np.full(5, 1e-3)], -1)
    agents = [rv.Agent(start=p[0], start_velocity=jnp.zeros(2), end=p[-1], end_velocity=jnp.zeros(2)) for p in (a, b)]
    prob = rv.Problem(M, agents, horizon=1.0, steps=4, collision=rv.Collision(sigma=0.1, radius=0.01))
    path = jnp.asarray(np.stack([a, b]))
    s = np.linspace(0, 1, 16)
    gaps = [np.linalg.norm((a[k] + s[:, None] * (a[k + 1] - a[k])) - (b[k] + s[:, None] * (b[k + 1] - b[k])), axis=1)
            for k in range(4)]  # fmt: skip
    assert np.min(gaps) > 0.02  # the samples see no collision
    c = rv.clearance(prob, path)
    assert c.verdict == "crossing" and not c.feasible
    assert c.pair_gap < 0 and c.pair_at[:3] == (0, 1, 1)


# -- the proof against exact geometry ------------------------------------------------------


def test_the_proof_agrees_with_the_exact_distance_of_segments_to_a_disk():
    """Random paths in the plane near a disk: the verdict is "proven clear" exactly where the
    exact segment–disk distance exceeds the radius, "crossing" where it does not (no random
    path comes within 1e-9 of the edge)."""
    M = rv.Euclidean(2)
    centre, radius = np.array([0.0, 0.0]), 0.5
    prob = one_agent(M, jnp.array([-2.0, 0.3]), jnp.array([2.0, -0.3]), obstacles=[rv.Disk(centre, radius, 1e-3)])
    rng = np.random.default_rng(0)
    verdicts = {"proven clear": 0, "crossing": 0}
    for _ in range(60):
        angle = np.sort(rng.uniform(0.2, np.pi - 0.2, 3))[::-1]  # over the top, left to right
        r = rng.uniform(radius + 0.01, 2.5 * radius, 3)  # nodes outside the disk
        mid = centre + r[:, None] * np.stack([np.cos(angle), np.sin(angle)], -1)
        path = np.concatenate([[[-2.0, 0.3]], mid, [[2.0, -0.3]]])
        exact = min(plane_segment_distance(path[k], path[k + 1], centre) for k in range(4)) - radius
        c = rv.clearance(prob, jnp.asarray(path)[None])
        assert c.verdict == ("proven clear" if exact > 0 else "crossing"), (exact, c)
        verdicts[c.verdict] += 1
        if exact > 0:  # the reported minimum is the disk's B = ‖q − c‖² − r², sampled from above
            assert c.obstacle >= (exact + radius) ** 2 - radius**2 - 1e-12
    assert min(verdicts.values()) >= 10  # both kinds occur


def test_a_batch_of_certificates_is_each_paths_own():
    """``clearances`` proves the paths of a batch together (one refinement call per round for
    all of them): each one's verdict, minima and where they are equal ``clearance`` of that
    path alone, with crossing, proven and uncertified paths in one batch (a crossing found in
    one problem ends its proof only), and the pairs' part likewise."""
    M = rv.Euclidean(2)
    rng = np.random.default_rng(1)
    probs, paths = [], []
    for _ in range(12):  # as in the exact-distance test: over the top of a disk, some through it
        angle = np.sort(rng.uniform(0.2, np.pi - 0.2, 3))[::-1]
        r = rng.uniform(0.51, 1.25, 3)
        mid = r[:, None] * np.stack([np.cos(angle), np.sin(angle)], -1)
        paths.append(np.concatenate([[[-2.0, 0.3]], mid, [[2.0, -0.3]]])[None])
        disk = rv.Disk(np.zeros(2), 0.5, 1e-3)
        probs.append(one_agent(M, jnp.array([-2.0, 0.3]), jnp.array([2.0, -0.3]), obstacles=[disk]))
    paths[3] = np.array([[[-2.0, 0.3], [-0.6, 0.1], [0.6, 0.1], [1.0, 0.0], [2.0, -0.3]]])  # through the disk
    y = 1.0 + 1e-15  # a segment 1e-15 from a disk: uncertified
    probs.append(one_agent(M, jnp.array([-2.0, y]), jnp.array([2.0, y]), obstacles=[rv.Disk(np.zeros(2), 1.0, 1e-6)]))
    paths.append(np.stack([np.linspace(-2.0, 2.0, 5), np.full(5, y)], -1)[None])

    def same(batch, alone):
        for a, b in zip(batch, alone):
            assert (a.verdict, a.feasible, a.obstacle_at[:2]) == (b.verdict, b.feasible, b.obstacle_at[:2])
            assert a.obstacle == pytest.approx(b.obstacle, rel=1e-12, abs=1e-15)
            assert a.obstacle_at[2] == pytest.approx(b.obstacle_at[2], abs=1e-12)
            assert a.pair_distance == pytest.approx(b.pair_distance, rel=1e-12)

    batch = clearances(probs, paths)
    same(batch, [rv.clearance(p, x) for p, x in zip(probs, paths)])
    verdicts = [c.verdict for c in batch]
    assert {"proven clear", "crossing"} <= set(verdicts[:-1]) and verdicts[-1] == "uncertified"

    # pairs: two agents passing 1e-3 apart between the samples (crossing), or 0.5 apart (clear)
    a = np.stack([np.linspace(-1.75, 2.25, 5), np.zeros(5)], -1)
    col = rv.Collision(sigma=0.1, radius=0.01)
    probs, paths = [], []
    for dy in (1e-3, 0.5, 0.05):
        b = np.stack([np.linspace(1.75, -2.25, 5), np.full(5, dy)], -1)
        agents = [rv.Agent(start=p[0], start_velocity=np.zeros(2), end=p[-1], end_velocity=np.zeros(2)) for p in (a, b)]
        probs.append(rv.Problem(M, agents, horizon=1.0, steps=4, collision=col))
        paths.append(np.stack([a, b]))
    batch = clearances(probs, paths)
    assert [c.verdict for c in batch] == ["crossing", "proven clear", "proven clear"]
    for c, alone in zip(batch, (rv.clearance(p, x) for p, x in zip(probs, paths))):
        assert (c.verdict, c.pair_at[:3]) == (alone.verdict, alone.pair_at[:3])
        assert c.pair_gap == pytest.approx(alone.pair_gap, rel=1e-12, abs=1e-15)


def test_a_gap_below_rounding_is_uncertified_never_clear():
    """A segment that passes a disk at 1e-15: no sample is inside, no bound settles it."""
    M = rv.Euclidean(2)
    disk = rv.Disk(jnp.array([0.0, 0.0]), 1.0, tau=1e-6)
    y = 1.0 + 1e-15
    prob = one_agent(M, jnp.array([-2.0, y]), jnp.array([2.0, y]), obstacles=[disk])
    path = jnp.asarray(np.stack([np.linspace(-2.0, 2.0, 5), np.full(5, y)], -1))[None]
    c = rv.clearance(prob, path)
    assert c.verdict == "uncertified" and not c.feasible and not c.proven


def test_a_general_obstacle_is_proven_only_with_a_lipschitz_constant():
    """B(x) = ‖x − c‖ − r is 1-Lipschitz: with lipschitz=1 the proof catches the thin crossing
    that the samples miss; without it the certificate can only sample, and says so."""
    M = rv.Euclidean(2)
    c0 = jnp.array([0.031, 0.0])

    def barrier(x):
        return jnp.sqrt(jnp.sum((x - c0) ** 2) + 1e-300) - 0.01

    path = jnp.asarray(np.stack([np.linspace(-2.0, 2.0, 5), np.zeros(5)], -1))[None]
    around = path.at[0, 2, 1].set(0.5)
    for lipschitz, verdicts in ((None, ("sampled clear", "sampled clear")), (1.0, ("crossing", "proven clear"))):
        ob = rv.Obstacle(barrier=barrier, tau=1e-6, lipschitz=lipschitz)
        prob = one_agent(M, path[0, 0], path[0, -1], obstacles=[ob])
        assert (rv.clearance(prob, path).verdict, rv.clearance(prob, around).verdict) == verdicts
    with pytest.raises(ValueError, match="lipschitz"):
        one_agent(M, path[0, 0], path[0, -1], obstacles=[rv.Obstacle(barrier=barrier, tau=1.0, lipschitz=-1.0)])


def test_a_converged_solution_is_proven_clear():
    sol = rv.solve(sphere_example(steps=32))
    c = rv.clearance(sol.problem, sol.path)
    assert sol.converged and c.verdict == "proven clear" and c.proven


# -- cases kept from the sampled certificate -----------------------------------------------


def test_clearance_catches_a_segment_through_a_cap():
    """Every node is outside the polar cap, but the middle segment runs over the pole."""
    M = rv.Sphere(2)
    cap = rv.Cap(jnp.array([0.0, 0.0, 1.0]), 0.3, tau=0.1)
    start, end = sphere_point(1.0, 0.0), sphere_point(1.0, np.pi)
    prob = one_agent(M, start, end, obstacles=[cap])
    path = jnp.stack([start, sphere_point(0.6, 0.0), sphere_point(0.35, 0.0), sphere_point(0.35, np.pi), end])[None]
    at_nodes = jax.vmap(lambda x: cap.clearance(M, x))(path[0])
    assert float(jnp.min(at_nodes)) > 0  # node-only checks pass
    assert np.isfinite(float(rv.energy(prob, path)))  # and J_h is finite
    c = rv.clearance(prob, path, samples=16)
    assert not c.feasible and c.verdict == "crossing"
    assert c.obstacle < -0.25  # the segment reaches the pole, θ = 0
    assert c.obstacle_at[:2] == (0, 2)
    around = jnp.stack(
        [start, sphere_point(0.8, 0.4), sphere_point(0.6, np.pi / 2), sphere_point(0.8, np.pi - 0.4), end]
    )
    assert rv.clearance(prob, around[None]).verdict == "proven clear"


def test_clearance_of_pairs_between_nodes():
    """Two agents swap places on a line: at the nodes they are apart, mid-segment they meet."""
    M = rv.Euclidean(2)
    a = [jnp.array([-1.0, 0.0]), jnp.array([-0.1, 0.0]), jnp.array([0.1, 0.0]), jnp.array([1.0, 0.0])]
    path = jnp.stack([jnp.stack(a[:3] + [a[3]] * 2), jnp.stack([-p for p in a[:3]] + [-a[3]] * 2)])
    agents = [rv.Agent(start=p[0], start_velocity=jnp.zeros(2), end=p[-1], end_velocity=jnp.zeros(2)) for p in path]
    prob = rv.Problem(M, agents, horizon=1.0, steps=4, collision=rv.Collision(sigma=0.1, radius=0.02))
    assert float(jnp.min(jnp.linalg.norm(path[0] - path[1], axis=-1))) >= 0.2
    c = rv.clearance(prob, path, samples=9)
    assert c.pair_distance == pytest.approx(0.0, abs=1e-12)
    assert c.pair_gap < 0 and not c.feasible
    assert c.pair_at[:3] == (0, 1, 1)


# -- the solvers' segment test -------------------------------------------------------------


def _lipschitz_cases():
    S2 = rv.Sphere(2)
    cap = rv.Cap(jnp.array([0.0, 0.0, 1.0]), 0.4, tau=0.1)
    sphere_agents = [
        rv.Agent(start=sphere_point(1.2, 0.0), start_velocity=jnp.zeros(3), end=sphere_point(1.2, 2.5),
                 end_velocity=jnp.zeros(3)),
        rv.Agent(start=sphere_point(1.0, 2.5), start_velocity=jnp.zeros(3), end=sphere_point(1.0, 0.0),
                 end_velocity=jnp.zeros(3)),
    ]  # fmt: skip
    col = rv.Collision(sigma=0.1, radius=0.05)
    sphere = rv.Problem(S2, sphere_agents, horizon=1.0, steps=48, obstacles=[cap], collision=col)
    disk = rv.Disk(jnp.array([0.5, -1.2]), 0.5, tau=0.1, agent_radius=0.05)

    def plane(M, pad):
        agents = [
            rv.Agent(start=jnp.array([-2.0, 0.3, *pad]), start_velocity=jnp.zeros(2 + len(pad)),
                     end=jnp.array([2.0, -0.3, *pad]), end_velocity=jnp.zeros(2 + len(pad))),
            rv.Agent(start=jnp.array([2.0, 1.0, *pad]), start_velocity=jnp.zeros(2 + len(pad)),
                     end=jnp.array([-2.0, 0.2, *pad]), end_velocity=jnp.zeros(2 + len(pad))),
        ]  # fmt: skip
        return rv.Problem(M, agents, horizon=1.0, steps=48, obstacles=[disk], collision=col)

    return {  # problem, largest perturbation
        "S2 cap + pairs": (sphere, 0.09),
        "R2 disk + pairs": (plane(rv.Euclidean(2), ()), 0.6),
        "SE2 disk + pairs": (plane(rv.SE2(), (0.0,)), 0.6),
    }


def _dense_clear(prob, path, samples):
    """Clearance at ``samples`` points of every segment, in numpy (slerps on S², straight
    lines in the plane), independent of rvplan's code: (obstacles clear, pairs clear)."""
    path = np.asarray(path)
    s = np.linspace(0.0, 1.0, samples)
    sphere = isinstance(prob.manifold, rv.Sphere)
    pts = np.stack(
        [
            np.stack(
                [
                    slerp(p[k], p[k + 1], s) if sphere else p[k] + s[:, None] * (p[k + 1] - p[k])
                    for k in range(len(p) - 1)
                ]
            )
            for p in path
        ]
    )  # fmt: skip  (n, N, samples, *ps)
    ob = prob.obstacles[0]
    if sphere:
        theta = np.arccos(np.clip(pts @ np.asarray(ob.center), -1.0, 1.0))
        obstacle = theta - float(ob.radius)
        pair = np.arccos(np.clip(np.sum(pts[0] * pts[1], -1), -1.0, 1.0))
    else:
        q = pts[..., :2]
        obstacle = np.linalg.norm(q - np.asarray(ob.center), axis=-1) - float(ob.radius) - float(ob.agent_radius)
        pair = np.linalg.norm(q[0] - q[1], axis=-1)
    return bool(np.all(obstacle > 0)), bool(np.all(pair > 2.0 * float(prob.collision.radius)))


@pytest.mark.parametrize("name", ["S2 cap + pairs", "R2 disk + pairs", "SE2 disk + pairs"])
def test_lipschitz_segment_bound_and_the_solvers_test_are_sound(name):
    """On random paths, clear and not: segments the end-point bound settles are clear at 257
    points of every segment (numpy geometry); the solvers' test (bound, else 16 samples and
    the bound on the pieces between them) never passes a path that 257 numpy samples find
    crossing, nor one 16 of them do, and only paths the certificate proves; the certificate's
    proof is never contradicted by 257 numpy samples."""
    prob, largest = _lipschitz_cases()[name]
    M = prob.manifold
    base = geodesic_start(prob).path
    keys = jax.random.split(jax.random.key(3), 48)
    scales = largest * jnp.linspace(0.0, 1.0, 48) ** 2

    def perturbed(key, s):
        z = s * jax.random.normal(key, base.shape)
        moved = jax.vmap(jax.vmap(lambda x, v: M.exp(x, M.proj(x, v))))(base, z)
        return moved.at[:, 0].set(base[:, 0]).at[:, -1].set(base[:, -1])

    paths = jax.vmap(perturbed)(keys, scales)
    tests = jax.jit(jax.vmap(lambda p: (segments_settled(prob, p), segments_clear(prob, p))))
    settled, solver = (np.asarray(a) for a in tests(paths))
    dense16 = np.array([all(_dense_clear(prob, p, 16)) for p in paths])
    dense257 = np.array([all(_dense_clear(prob, p, 257)) for p in paths])
    proof = [rv.clearance(prob, p).verdict for p in paths]
    proven = np.array([v == "proven clear" for v in proof])
    assert np.all(dense257[settled])  # the bound is sound
    assert np.all(dense257[solver]) and np.all(dense16[solver]) and np.all(proven[solver])
    assert np.all(dense257[proven])
    assert all(v == "crossing" for i, v in enumerate(proof) if not dense257[i])
    # the test could fail: paths of every kind occur, and the solvers' test proves paths
    # the bound alone does not settle
    assert settled.sum() >= 5 and (~dense16).sum() >= 5 and (solver & ~settled).sum() >= 1


def test_profile_matches_numpy_geometry():
    prob, _ = _lipschitz_cases()["S2 cap + pairs"]
    path = geodesic_start(prob).path
    profile = clearance_profile(prob, path, 9)
    s = np.linspace(0.0, 1.0, 9)
    pts = np.stack([np.stack([slerp(p[k], p[k + 1], s) for k in range(len(p) - 1)]) for p in np.asarray(path)])
    theta = np.arccos(np.clip(pts @ np.asarray(prob.obstacles[0].center), -1.0, 1.0)) - 0.4
    np.testing.assert_allclose(np.asarray(profile.obstacle), theta, atol=1e-9)
    pair = np.arccos(np.clip(np.sum(pts[0] * pts[1], -1), -1.0, 1.0))
    np.testing.assert_allclose(np.asarray(profile.pair_distance)[0], pair, atol=1e-9)


def points_and_directions(rng, K, dim):
    """K random points of S^dim (K, dim + 1) and a random unit tangent at each."""
    x = rng.normal(size=(K, dim + 1))
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    u = rng.normal(size=x.shape)
    u -= np.sum(u * x, -1, keepdims=True) * x
    return x, u / np.linalg.norm(u, axis=-1, keepdims=True)


def test_a_trials_segment_motions_from_its_windows_ratios_are_the_logs():
    # A Newton trial's segment test takes θ / sin θ of its segments from its J_h's windows
    # (tangent.segment_ratios of window_values' scalars) instead of an arc tangent per log:
    # the motions must be the logs (to rounding, relative to the segment's length), on short
    # segments (the windows' series branch), long ones, and with an antipodal segment (the
    # logs' convention: the whole path takes the logs' way); the verdicts the same.
    cl = sys.modules["rvplan.clearance"]
    tg = sys.modules["rvplan.solvers.tangent"]
    prob = sphere_example(steps=16)
    M, col = prob.manifold, prob.collision
    short = np.asarray(geodesic_start(prob).path)
    rng = np.random.default_rng(5)
    wide = short + 0.6 * rng.normal(size=short.shape)
    wide[:, 0], wide[:, -1] = short[:, 0], short[:, -1]
    wide /= np.linalg.norm(wide, axis=-1, keepdims=True)
    antipode = wide.copy()
    antipode[1, 6] = -antipode[1, 5]

    @jax.jit
    def both(path):
        it = tg.Iterate(path, jnp.zeros_like(path[:, -1]))
        _, scalars = tg.window_values(prob, it)
        ratios = tg.segment_ratios(prob, scalars)
        verdicts = (segments_clear(prob, path, ratios=ratios), segments_clear(prob, path))
        return cl._motions(M, col, path, ratios), cl._motions(M, col, path), verdicts

    lengths = {}
    for name, path in (("short", short), ("wide", wide), ("antipodal", antipode)):
        path = jnp.asarray(path)
        (v, w), (v_log, w_log), (with_ratios, with_logs) = both(path)
        theta = np.asarray(jax.vmap(jax.vmap(M.dist))(path[:, :-1], path[:, 1:]))
        lengths[name] = theta.max()
        tol = 1e-13 * theta + 1e-15
        for a, b in ((v, v_log), (w, w_log)):
            np.testing.assert_array_less(np.max(np.abs(np.asarray(a) - np.asarray(b)), axis=-1), tol, err_msg=name)
        assert bool(with_ratios) == bool(with_logs), name
    # the windows' series branch (every sin²θ < SHORT), the full one, an antipode
    assert lengths["short"] < 0.2 and lengths["wide"] > 0.5 and lengths["antipodal"] > np.pi - 1e-9


@pytest.mark.parametrize("dim", [2, 3])
def test_sphere_segment_motions_in_closed_form_are_the_logs(dim):
    # segment_motion's end log and the listed test's pieces' motions come from the segment's
    # velocity (no log); they must be the logs they stand for: log_y x, and for every piece of
    # every round (log_a b, log_b a)
    cl = sys.modules["rvplan.clearance"]  # (rvplan.clearance the function shadows the module)
    M = rv.Sphere(dim)
    rng = np.random.default_rng(dim)
    x, u = points_and_directions(rng, 64, dim)
    theta = np.concatenate([np.geomspace(1e-9, 1.0, 32), np.linspace(1.0, 3.0, 32)])[:, None]
    y = np.cos(theta) * x + np.sin(theta) * u
    x, y = jnp.asarray(x), jnp.asarray(y)

    @jax.jit
    def motions(x, y):
        v = jax.vmap(M.log)(x, y)
        end = jax.vmap(lambda a, b: cl.segment_motion(M, None, a, b)[1])(x, y)
        rounds = []
        for r in range(cl.PIECES + 1):
            a, b, (la, lb) = jax.vmap(lambda x_, y_, v_: cl._piece(M, None, x_, y_, v_, r))(x, y, v)
            rounds.append((la, lb, jax.vmap(M.log)(a, b), jax.vmap(M.log)(b, a)))
        return end, jax.vmap(M.log)(y, x), rounds

    end, log_yx, rounds = motions(x, y)
    tol = 1e-13 * theta[:, 0] + 1e-15  # relative to the segment's length, above the points' rounding

    def close(a, b):
        np.testing.assert_array_less(np.max(np.abs(np.asarray(a) - np.asarray(b)), axis=-1), tol)

    close(end, log_yx)
    for la, lb, log_ab, log_ba in rounds:
        close(la, log_ab)
        close(lb, log_ba)


@pytest.mark.parametrize("dim", [2, 3])
def test_a_standing_caps_segment_minimum_is_exact(dim):
    # Cap.segment_minimum (the whole-segment bound of standing caps: the obstacles are then
    # never sampled) against 4,001 numpy slerp points of each segment: never above their
    # minimum, and within the samples' spacing² of it; segments of 1e-9 … 3 rad, centres off
    # the arc, on it, at an end, inside and outside the cap
    M = rv.Sphere(dim)
    rng = np.random.default_rng(10 + dim)
    K = 96
    x, u = points_and_directions(rng, K, dim)
    theta = np.concatenate([np.geomspace(1e-9, 1e-2, 16), np.linspace(0.05, 3.0, K - 16)])[:, None]
    y = np.cos(theta) * x + np.sin(theta) * u
    c = rng.normal(size=x.shape)
    c[::4] = np.cos(0.4 * theta[::4]) * x[::4] + np.sin(0.4 * theta[::4]) * u[::4]  # on the arc
    c[1::8] = x[1::8]  # at the segment's start
    c /= np.linalg.norm(c, axis=-1, keepdims=True)
    radius = 0.3
    exact = np.asarray(
        jax.jit(jax.vmap(lambda c_, a, b: rv.Cap(c_, radius, 1.0).segment_minimum(M, a, b)))(
            jnp.asarray(c), jnp.asarray(x), jnp.asarray(y)
        )
    )
    s = np.linspace(0.0, 1.0, 4001)[:, None, None]
    points = np.cos(s * theta) * x + np.sin(s * theta) * u  # (S, K, dim + 1)
    sampled = np.min(np.arccos(np.clip(np.sum(points * c, -1), -1.0, 1.0)), axis=0) - radius
    assert np.all(np.isfinite(exact))
    assert np.all(exact <= sampled + 1e-12)
    # arccos near 0 (a centre on the arc) loses half the digits: sqrt(eps) there
    np.testing.assert_array_less(sampled - exact, (theta[:, 0] / 4000) ** 2 + 3e-8)
    # and the solvers' and the certificate's verdicts follow the minimum: a segment through
    # the cap (inside, between the ends) is not clear, one beside it is
    through = (exact < -1e-3) & (np.minimum(*(np.arccos(np.clip(np.sum(e * c, -1), -1, 1)) for e in (x, y))) > radius)
    assert through.sum() >= 3


@pytest.mark.parametrize("dim", [2, 3])
def test_a_standing_caps_segment_verdict_is_its_minimums(dim):
    # Cap.segment_clear (the solvers' test, by comparisons) against segment_minimum > margin
    # (the certificate's value): the same verdict wherever the minimum is more than 1e-12 from
    # the margin; segments of 0 … π (antipodal ones along M.log's direction), centres on the
    # arc and at an end, radii up to beyond π/2 and π, margins 0 to 0.05
    M = rv.Sphere(dim)
    rng = np.random.default_rng(20 + dim)
    K = 400
    x, u = points_and_directions(rng, K, dim)
    theta = np.concatenate([[0.0, 0.0], np.geomspace(1e-9, 1e-2, 30), np.linspace(0.05, 3.1, K - 40), [np.pi] * 8])
    y = np.cos(theta[:, None]) * x + np.sin(theta[:, None]) * u
    y[-8:] = -x[-8:]  # exactly antipodal: the arc M.log chooses
    c = rng.normal(size=x.shape)
    on = np.arange(K) % 5 == 0
    c[on] = np.cos(0.4 * theta[on, None]) * x[on] + np.sin(0.4 * theta[on, None]) * u[on]  # on the arc
    c[1::9] = x[1::9]  # at the start
    c /= np.linalg.norm(c, axis=-1, keepdims=True)
    args = (jnp.asarray(c), jnp.asarray(x), jnp.asarray(y))
    for radius in (0.05, 0.3, 1.2, 1.7, 3.2):
        for margin in (0.0, 1e-6, 0.05):
            cap = lambda c_: rv.Cap(c_, radius, 1.0)  # noqa: E731
            low = jax.jit(jax.vmap(lambda c_, a, b: cap(c_).segment_minimum(M, a, b)))(*args)
            clear = jax.jit(jax.vmap(lambda c_, a, b: cap(c_).segment_clear(M, a, b, margin)))(*args)
            low, clear = np.asarray(low), np.asarray(clear)
            decided = np.abs(low - margin) > 1e-12
            np.testing.assert_array_equal(clear[decided], (low > margin)[decided])
            if radius < 1.0:
                assert 0 < clear.sum() < K  # both verdicts occur
    # float32: the same verdicts away from the boundary, by float32's rounding
    args32 = [a.astype(jnp.float32) for a in args]
    low = np.asarray(jax.vmap(lambda c_, a, b: rv.Cap(c_, 0.3, 1.0).segment_minimum(M, a, b))(*args32))
    clear = np.asarray(jax.vmap(lambda c_, a, b: rv.Cap(c_, 0.3, 1.0).segment_clear(M, a, b, 1e-3))(*args32))
    decided = np.abs(low - 1e-3) > 1e-4
    np.testing.assert_array_equal(clear[decided], (low > 1e-3)[decided])


def test_a_standing_cap_is_decided_without_samples_and_agrees_with_the_certificate():
    # a cap grazed between the nodes: the solvers' test (exact minimum, no samples) and the
    # certificate agree on either side of tangency, at a margin of 1e-6 rad
    M = rv.Sphere(2)
    for gap, clear in ((1e-6, True), (-1e-6, False)):
        # the equator from longitude -0.5 to 0.5; a cap of radius 0.2 centred above its midpoint
        cap = rv.Cap(sphere_point(np.pi / 2 - 0.2 - gap, 0.0), 0.2, 1e-6)
        prob = one_agent(M, sphere_point(np.pi / 2, -0.5), sphere_point(np.pi / 2, 0.5), obstacles=[cap])
        path = jnp.stack([sphere_point(np.pi / 2, t) for t in (-0.5, -0.25, -0.05, 0.25, 0.5)])[None]
        cl = sys.modules["rvplan.clearance"]
        assert cl.obstacles_exact(prob)
        assert bool(jax.jit(lambda p: segments_clear(prob, p))(path)) is clear
        assert rv.clearance(prob, path).verdict == ("proven clear" if clear else "crossing")


def test_sums_written_out_are_the_reductions():
    from rvplan.manifolds._numerics import sum_last

    for k in range(1, 7):
        a = jax.random.normal(jax.random.key(k), (5, 7, k))
        np.testing.assert_allclose(np.asarray(sum_last(a)), np.sum(np.asarray(a), -1), rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("M", [rv.Euclidean(2), rv.SE2(mass=2.0, inertia=0.5), rv.Euclidean(3)], ids=repr)
def test_a_standing_disks_segment_minimum_is_the_exact_distance(M):
    # Disk.segment_minimum (Ball's in ℝ³) against the exact distance of a point to a straight
    # segment written here; zero-length segments and centres on the segment included
    rng = np.random.default_rng(7)
    k = M.position_size
    K = 64
    x, y = rng.normal(size=(K, M.point_shape[0])), rng.normal(size=(K, M.point_shape[0]))
    y[:4] = x[:4]  # a segment of length 0
    c = rng.normal(size=(K, k))
    c[4:12] = x[4:12, :k] + 0.3 * (y[4:12, :k] - x[4:12, :k])  # on the segment
    kind = rv.Ball if k == 3 else rv.Disk
    got = np.asarray(
        jax.jit(jax.vmap(lambda c_, a, b: kind(c_, 0.25, 1.0, agent_radius=0.05).segment_minimum(M, a, b)))(
            jnp.asarray(c), jnp.asarray(x), jnp.asarray(y)
        )
    )
    want = np.array([plane_segment_distance(x[i, :k], y[i, :k], c[i]) - 0.3 for i in range(K)])
    np.testing.assert_allclose(got, want, atol=1e-14)
    assert np.all(got[4:12] < 0)


@pytest.mark.study  # moved out of the quick tier (its 8-minute aim)
def test_the_certificate_of_a_solution_is_not_computed_twice(monkeypatch):
    # rv.solve certifies its solution; rv.clearance of the same problem and an equal path returns
    # that certificate, and computes anew for another path, another samples or another problem
    cl = sys.modules["rvplan.clearance"]
    prob = sphere_example(steps=16)
    sol = rv.solve(prob)
    calls = []
    original = cl._clearances
    monkeypatch.setattr(cl, "_clearances", lambda *a: calls.append(1) or original(*a))
    first = rv.clearance(prob, np.array(sol.path))
    assert calls == [] and first.verdict == "proven clear"
    M, moved = prob.manifold, np.array(sol.path)
    x = jnp.asarray(moved[0, 5])
    moved[0, 5] = np.asarray(M.exp(x, 1e-3 * M.proj(x, jnp.array([1.0, 2.0, 3.0]))))  # one node moved
    other = rv.clearance(prob, moved)
    assert len(calls) == 1
    assert rv.clearance(prob, moved) is other and len(calls) == 1  # the last one, again
    rv.clearance(prob, moved, samples=9)
    rv.clearance(prob.replace(horizon=jnp.asarray(4.0)), moved)
    assert len(calls) == 3
    rv.clearance(prob, moved)
    monkeypatch.setattr(cl, "MAX_ROUNDS", cl.MAX_ROUNDS - 1)  # another setting of the proof
    rv.clearance(prob, moved)
    assert len(calls) == 5
    monkeypatch.setattr(cl, "_LAST", [])
    fresh = rv.clearance(prob, np.array(sol.path))
    assert fresh == first
