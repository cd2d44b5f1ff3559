"""Independent checks of a discrete solution against the continuous problem (DESIGN.md §4).

Nothing here uses the discrete energy: the node sequence is read as samples of a smooth
curve and the *continuous* conditions are evaluated on it.

* Covariant derivatives. Around node k a polynomial x̃(t) in the ambient coordinates
  interpolates 7 nodes centred on k (one-sided 8-node windows within three nodes of either
  end): every derivative used is O(h⁴) on exact samples. The one-sided windows have error
  constants up to ~20× the centred one (node 1 and N − 1), so on coarse grids the largest
  residual sits next to the ends. Wider one-sided windows converge faster but amplify
  rounding (~Σ|w| eps / h⁴) three times more, which costs more at large N than it gains.
  On an embedded space the Levi-Civita derivative of a tangent field along the curve is the
  projected ambient derivative,
  D_t W = P_x̃ (dW/dt), so

      ẋ = x̃',   D_tẋ = P x̃'',   D_t²ẋ = P (D_tẋ)',   D_t³ẋ = P (D_t²ẋ)',

  each derivative taken by forward-mode autodiff of the interpolant (flat spaces: P = I;
  SO(3): P_x W = x skew(xᵀW); Hⁿ: the Minkowski projection).
* EL residual  r = D_t³ẋ + R(D_tẋ, ẋ)ẋ − κ D_tẋ + grad_i V  at every interior node, R from
  ``M.curvature``, grad_i V by autodiff of the potential and ``M.egrad_to_rgrad``. It is
  reported relative to the largest of the four terms over the path, so it reads as an error.
* Natural boundary conditions at T (DESIGN.md §1 table) from the one-sided derivatives at
  the end node, with the shape operator of S in case 3.
* Clearance along dense points of every geodesic segment between nodes, so that a path whose
  nodes are free but whose segments cross an obstacle ("tunnelling") is caught.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from ._programs import program
from .energy import node_potential

# -- finite-difference interpolants -------------------------------------------------------


def _taylor_weights(offsets):
    """W (p, p) with c = W y the Taylor coefficients (in units of h) at 0 of the
    polynomial of degree p − 1 through the samples y at the integer ``offsets``."""
    o = np.asarray(offsets, dtype=np.float64)
    vander = o[:, None] ** np.arange(len(o))[None, :]
    return np.linalg.inv(vander)


_ONE_SIDED = 8


@functools.lru_cache(maxsize=64)
def _stencils(N: int):
    """Node indices (N + 1, P) and Taylor weights (N + 1, P, P) for every node 0 … N.

    Centred 7-point windows where they fit (padded with zero-weight dummies to P nodes),
    one-sided P-point windows within 3 nodes of either end (P = ``_ONE_SIDED``).
    """
    P = _ONE_SIDED
    idx = np.zeros((N + 1, P), dtype=np.int32)
    W = np.zeros((N + 1, P, P))
    for k in range(N + 1):
        if 3 <= k <= N - 3:
            nodes = np.arange(k - 3, k + 4)
            w = np.zeros((P, P))
            w[:7, :7] = _taylor_weights(nodes - k)
            nodes = np.concatenate([nodes, np.full(P - 7, k)])  # dummies, weight 0
        else:
            start = 0 if k < 3 else N - P + 1
            nodes = np.arange(start, start + P)
            w = _taylor_weights(nodes - k)
        idx[k], W[k] = nodes, w
    return idx, W


def _curve_derivatives(M, coeffs):
    """x, ẋ, D_tẋ, D_t²ẋ, D_t³ẋ at s = 0 of x̃(s) = Σ_j coeffs[j] s^j (s in time units)."""
    one = jnp.ones((), coeffs.dtype)

    def X(s):
        out = coeffs[-1]
        for c in coeffs[-2::-1]:
            out = out * s + c
        return out

    def d(f):
        return lambda s: jax.jvp(f, (s,), (one,))[1]

    def covariant(f):
        return lambda s: M.proj(X(s), d(f)(s))

    vel = d(X)
    acc = covariant(vel)
    jerk = covariant(acc)
    snap = covariant(jerk)
    s0 = jnp.zeros((), coeffs.dtype)
    return X(s0), vel(s0), acc(s0), jerk(s0), snap(s0)


def _node_coefficients(path, h, nodes):
    """Taylor coefficients (n, len(nodes), P, *ps) of the local interpolants at ``nodes``."""
    N = path.shape[1] - 1
    idx, W = _stencils(N)
    scale = (1.0 / h) ** jnp.arange(_ONE_SIDED, dtype=path.dtype)  # coefficients per s^j, s = t − t_k
    Wt = jnp.asarray(W[nodes], path.dtype) * scale[None, :, None]  # (K, P coefficients, P nodes)
    windows = path[:, idx[nodes]]  # (n, K, P, *ps)
    return jnp.einsum("kjl,nkl...->nkj...", Wt, windows)


# -- clearance ----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Clearance:
    """Minimum clearance over dense points of every segment of a path.

    Attributes:
      obstacle: min over obstacles of the barrier value B (> 0 in free space; +inf when
        there are no obstacles). Units are the obstacle's: ‖q − c‖² − (d + r)² for a
        ``Disk``, θ − r for a ``Cap``, B(x) for an ``Obstacle``.
      pair_distance: min distance d_ij between two agents at equal times (+inf for one agent).
      pair_gap: min of d_ij − 2d (d: ``collision.radius``; 0 without a collision term).
      feasible: obstacle > 0 and (without a collision term, or pair_gap > 0).
      obstacle_at: (agent, segment k, fraction s along it) of the obstacle minimum, or None.
      pair_at: (agent i, agent j, segment k, s) of the pair minimum, or None.
      samples: points per segment (both ends included).
    """

    obstacle: float
    pair_distance: float
    pair_gap: float
    feasible: bool
    obstacle_at: tuple | None
    pair_at: tuple | None
    samples: int


SEGMENT_SAMPLES_DEFAULT = 16


def _dense(M, path, samples):
    """Points along every geodesic segment: (n, N, samples, *ps)."""
    s = jnp.linspace(0.0, 1.0, samples, dtype=path.dtype)

    def segment(x, y):
        v = M.log(x, y)
        return jax.vmap(lambda t: M.exp(x, t * v))(s)

    return jax.vmap(jax.vmap(segment))(path[:, :-1], path[:, 1:])


def _obstacle_clearance(prob, pts):
    """Smallest obstacle clearance at every dense point (n, N, samples) (+∞ without obstacles)."""
    M = prob.manifold
    flat = pts.reshape((-1,) + tuple(M.point_shape))
    if prob.obstacles:
        from .potentials import obstacles_clearance

        return jax.vmap(lambda x: obstacles_clearance(M, prob.obstacles, x))(flat).reshape(pts.shape[:3])
    return jnp.full(pts.shape[:3], jnp.inf, pts.dtype)


def obstacles_clear(prob, path, samples: int = SEGMENT_SAMPLES_DEFAULT):
    """Traceable: every dense point of every segment is outside every obstacle (NaN: not clear).

    Sampling runs only where the end-point Lipschitz bound (``_obstacles_settled``) does not
    settle every segment."""
    if not prob.obstacles:
        return jnp.all(jnp.isfinite(path))
    return _unless_settled(_obstacles_sampled, _obstacles_settled(prob, path), prob, path, samples)


def _obstacles_sampled(prob, path, samples):
    return jnp.all(_obstacle_clearance(prob, _dense(prob.manifold, path, samples)) > 0)


def _obstacles_settled(prob, path):
    """Traceable: every segment proven clear of every obstacle by the Lipschitz bound
    (``potentials.obstacles_segment_bound``), or None where an obstacle has none."""
    from .potentials import obstacles_segment_bound

    lb = obstacles_segment_bound(prob.manifold, prob.obstacles, path)
    return None if lb is None else jnp.all(lb > bound_margin(path))


def _pairs_listed(prob) -> bool:
    """Whether pair tests go through neighbour lists (many agents with a collision term)."""
    from .neighbors import DENSE_MAX_AGENTS

    return prob.collision is not None and prob.n_agents > DENSE_MAX_AGENTS


@program(static_argnames=("samples", "pairs"))
def _clearance_arrays(prob, path, samples, pairs=True):
    M = prob.manifold
    pts = _dense(M, path, samples)
    n = path.shape[0]
    obs = _obstacle_clearance(prob, pts)
    if not pairs:
        return obs, jnp.full((1,) + pts.shape[1:3], jnp.inf, path.dtype), jnp.zeros((), path.dtype)
    if n > 1:
        i, j = np.triu_indices(n, 1)
        col = prob.collision
        if col is not None:
            sq = jax.vmap(jax.vmap(jax.vmap(lambda a, b: col.sqdist(M, a, b))))(pts[i], pts[j])
            radius = col.radius
        else:
            sq = jax.vmap(jax.vmap(jax.vmap(M.sqdist)))(pts[i], pts[j])
            radius = jnp.zeros((), path.dtype)
        dist = jnp.sqrt(jnp.maximum(sq, 0.0))
    else:
        dist = jnp.full((1,) + pts.shape[1:3], jnp.inf, path.dtype)
        radius = jnp.zeros((), path.dtype)
    return obs, dist, radius


#: dense points per segment in ``rv.clearance`` and in the solvers' step acceptance (the same
#: number, so a path the solver accepts is one the certificate passes).
SEGMENT_SAMPLES = SEGMENT_SAMPLES_DEFAULT


def bound_margin(path):
    """How far above zero a Lipschitz lower bound must be to settle a segment: well above
    the rounding of the distances it is made of (in the path's precision)."""
    return 64.0 * jnp.finfo(path.dtype).eps * (1.0 + jnp.max(jnp.abs(path)))


def _settled(prob, path):
    """Traceable: every segment is proven clear by Lipschitz bounds from its two ends (no
    sampling), or None where an obstacle has no such bound (a general ``Obstacle``).

    Obstacles: ``potentials.obstacles_segment_bound``. Pairs: along constant-speed segments
    of lengths δ_i, δ_j the pair distance is at least (d0 + d1 − δ_i − δ_j) / 2 (triangle
    inequality from both ends). Both bounds hold along the whole segment, so a settled path
    passes the sampled test too (the bound is sufficient, not necessary: a segment it does
    not settle is sampled).
    """
    M = prob.manifold
    settled = jnp.asarray(True)
    if prob.obstacles:
        obstacles = _obstacles_settled(prob, path)
        if obstacles is None:
            return None
        settled = settled & obstacles
    if prob.collision is not None and prob.n_agents > 1:
        from .neighbors import pair_segment_bound, segment_lengths

        col = prob.collision
        i, j = np.triu_indices(prob.n_agents, 1)
        d = jnp.sqrt(jnp.maximum(jax.vmap(jax.vmap(lambda a, b: col.sqdist(M, a, b)))(path[i], path[j]), 0.0))
        lengths = segment_lengths(M, col, path)
        lb = pair_segment_bound(d[:, :-1], d[:, 1:], lengths[i], lengths[j])
        settled = settled & jnp.all(lb > 2.0 * col.radius + bound_margin(path))
    return settled


def segments_clear(prob, path, samples: int = SEGMENT_SAMPLES):
    """Traceable: True where ``path`` stays clear of every obstacle and every other agent at
    ``samples`` points of each geodesic segment (a NaN is never clear). Every pair is
    tested (O(n²) memory); the many-agent solver uses ``neighbors.segments_clear``.

    Segments proven clear by Lipschitz bounds from their ends (``_settled``) are not
    sampled: the sampled test runs only when some segment is not settled that way.
    """
    if not prob.obstacles and prob.collision is None:
        return jnp.all(jnp.isfinite(path))
    return _unless_settled(_sampled_clear, _settled(prob, path), prob, path, samples)


def _unless_settled(sampled, settled, prob, path, samples):
    """``sampled(prob, path, samples)`` unless ``settled`` (None: always sampled); a NaN in
    the path is never clear."""
    if settled is None:
        return sampled(prob, path, samples)
    # a yes/no answer: no derivative flows through it (and custom_vmap has no reverse mode)
    prob, path, settled = jax.lax.stop_gradient((prob, path, settled))
    return jnp.all(jnp.isfinite(path)) & _sampled_unless_settled(sampled, samples)(settled, prob, path)


def _sampled_clear(prob, path, samples):
    obs, dist, radius = _clearance_arrays(prob, path, samples)
    ok = jnp.all(obs > 0)  # False on NaN
    if prob.collision is not None and prob.n_agents > 1:
        ok = ok & jnp.all(dist - 2.0 * radius > 0)
    return ok


@functools.cache
def _sampled_unless_settled(sampled, samples: int):
    """True where settled, else the sampled test; batched (``vmap``), the sampling runs for
    the whole batch only when some member is not settled (a plain ``lax.cond`` would become
    a select and sample every time)."""

    @jax.custom_batching.custom_vmap
    def test(settled, prob, path):
        return jax.lax.cond(settled, lambda: jnp.asarray(True), lambda: sampled(prob, path, samples))

    @test.def_vmap
    def rule(axis_size, in_batched, settled, prob, path):
        settled_b, prob_b, path_b = in_batched
        settled = settled if settled_b else jnp.broadcast_to(settled, (axis_size,))
        axes = (jax.tree.map(lambda b: 0 if b else None, prob_b), 0 if path_b else None)

        def sample_all():
            return settled | jax.vmap(lambda pr, p: sampled(pr, p, samples), in_axes=axes)(prob, path)

        return jax.lax.cond(jnp.all(settled), lambda: jnp.ones(axis_size, bool), sample_all), True

    return test


def clearance(prob, path, samples: int = SEGMENT_SAMPLES) -> Clearance:
    """Clearance of ``path`` (n, N + 1, *ps) along ``samples`` points of each segment."""
    if int(samples) != samples or samples < 2:
        raise ValueError(f"samples: need an integer >= 2, got {samples!r}")
    path = jnp.asarray(path)
    expected = (prob.n_agents, prob.steps + 1, *prob.manifold.point_shape)
    if path.shape != expected:
        raise ValueError(f"path: expected shape {expected}, got {path.shape}")
    listed = _pairs_listed(prob)
    obs, dist, radius = (np.asarray(a) for a in _clearance_arrays(prob, path, int(samples), pairs=not listed))
    s = np.linspace(0.0, 1.0, samples)
    o_min = float(np.min(obs))
    obstacle_at = None
    if prob.obstacles:
        a, k, q = np.unravel_index(np.argmin(obs), obs.shape)
        obstacle_at = (int(a), int(k), float(s[q]))
    pair_at, d_min = None, math.inf
    if listed:  # many agents: the pairs that can attain the minimum, from neighbour lists
        from .neighbors import sparse_pair_clearance

        d_min, (i, j, k, q) = sparse_pair_clearance(prob.manifold, prob.collision, path, int(samples))
        pair_at, radius = (i, j, k, float(s[q])), float(prob.collision.radius)
    elif prob.n_agents > 1:
        p, k, q = np.unravel_index(np.argmin(dist), dist.shape)
        i, j = np.triu_indices(prob.n_agents, 1)
        pair_at = (int(i[p]), int(j[p]), int(k), float(s[q]))
        d_min = float(dist[p, k, q])
    gap = d_min - 2.0 * float(radius)
    feasible = (o_min > 0) and (prob.collision is None or gap > 0)
    if not (np.all(np.isfinite(obs) | np.isposinf(obs)) and np.all(np.isfinite(dist) | np.isposinf(dist))):
        feasible = False  # a NaN anywhere is never certified
    return Clearance(o_min, d_min, gap, bool(feasible), obstacle_at, pair_at, int(samples))


# -- the residual report ------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Report:
    """Residuals of the continuous optimality conditions at a discrete solution.

    Attributes:
      el: (n_agents, N − 1, *point_shape) EL residual at the interior nodes 1 … N − 1,
        divided by ``scale`` (so it reads as a relative error).
      el_max: max over agents and nodes of ‖el‖ (relative).
      el_nodes: (n_agents, N − 1) ‖el‖ per node (relative).
      scale: the largest norm, over the path, of the four EL terms and of ‖ẋ‖/T³ and
        ‖D_tẋ‖/T² (the size D_t³ẋ has for the curve's speed over the horizon T; it keeps the
        scale meaningful where every term vanishes, as on a cubic geodesic).
      terms: max norm of each term: "D3" (D_t³ẋ), "curvature" (R(D_tẋ, ẋ)ẋ), "kappa" (κ D_tẋ),
        "potential" (grad V); and "no_curvature", the relative residual with R dropped.
      boundary: natural boundary residuals at T, absolute, max over agents (DESIGN.md §1):
        "tangential_acceleration" ‖P_TS D_tẋ‖ (cases 1, 3), "tangential_jerk"
        ‖P_TS(κẋ − D_t²ẋ) + A_{D_tẋ}ẋ‖ (cases 3, 4), "end_acceleration" ‖D_tẋ‖ (case 4);
        also the prescribed velocities read off the curve: "start_velocity" ‖ẋ(0) − v_0‖
        and "end_velocity" ‖ẋ(T) − v_N‖ (cases 1–3), and "end_on_set" (|c(x_N)|).
      end: per-agent arrays at T: "position", "velocity", "acceleration" (D_tẋ), "jerk"
        (D_t²ẋ) and "shape_term" (A_{D_tẋ}ẋ), for checks of other conditions.
      clearance: ``Clearance`` along dense points of all segments.
    """

    el: np.ndarray
    el_max: float
    el_nodes: np.ndarray
    scale: float
    terms: dict
    boundary: dict
    end: dict
    clearance: Clearance

    def __repr__(self):
        bd = ", ".join(f"{k}={v:.2e}" for k, v in self.boundary.items())
        c = self.clearance
        return (
            f"Report(el_max={self.el_max:.3e}, boundary={{{bd}}}, "
            f"clearance=(obstacle={c.obstacle:.4g}, pair_gap={c.pair_gap:.4g}, feasible={c.feasible}))"
        )


@program
def _residual_arrays(prob, path, v_end):
    M, N = prob.manifold, prob.steps
    h = prob.h
    interior = np.arange(1, N)
    coeffs = _node_coefficients(path, h, interior)  # (n, N − 1, P, *ps)
    _, vel, acc, jerk, snap = jax.vmap(jax.vmap(lambda c: _curve_derivatives(M, c)))(coeffs)
    nodes = path[:, 1:N]
    curv = jax.vmap(jax.vmap(lambda x, a, v: M.curvature(x, a, v, v)))(nodes, acc, vel)
    kap = prob.kappa * acc
    # grad_i V at each time: autodiff of the potential, then the metric
    egrad = jax.vmap(jax.grad(lambda X: node_potential(prob, X)), in_axes=1, out_axes=1)(nodes)
    gradv = jax.vmap(jax.vmap(M.egrad_to_rgrad))(nodes, egrad)
    res = snap + curv - kap + gradv
    norm = jax.vmap(jax.vmap(M.norm))
    terms = {
        "D3": norm(nodes, snap),
        "curvature": norm(nodes, curv),
        "kappa": norm(nodes, kap),
        "potential": norm(nodes, gradv),
    }
    no_r = norm(nodes, snap - kap + gradv)
    # the size D_t³ẋ has for a curve of this speed and acceleration over the horizon T
    T = prob.horizon
    natural = jnp.maximum(norm(nodes, vel) / T**3, norm(nodes, acc) / T**2)

    # one-sided derivatives at the ends
    ends = _node_coefficients(path, h, np.array([0, N]))
    xs, vs, accs, jerks, _ = jax.vmap(jax.vmap(lambda c: _curve_derivatives(M, c)))(ends)
    xT, vT, aT, jT = xs[:, 1], vs[:, 1], accs[:, 1], jerks[:, 1]
    out = {
        "res": res,
        "res_norm": norm(nodes, res),
        "terms": terms,
        "no_r": no_r,
        "natural": natural,
        "x0": path[:, 0],
        "v0": vs[:, 0],
        "xT": xT,
        "vT": vT,
        "aT": aT,
        "jT": jT,
    }
    if prob.case != 2:
        S, xN = prob.end_set, path[:, N]
        proj = jax.vmap(lambda s, x, w: s.tangent_proj(M, x, w))
        shape = jax.vmap(lambda s, x, nu, u: s.shape_operator(M, x, nu, u))(S, xN, aT, vT)
        out["shape"] = shape
        out["tan_acc"] = jax.vmap(M.norm)(xN, proj(S, xN, aT))
        out["tan_jerk"] = jax.vmap(M.norm)(xN, proj(S, xN, prob.kappa * vT - jT) + shape)
        out["on_set"] = jax.vmap(lambda s, x: s.violation(M, x))(S, xN)
    else:
        out["shape"] = jnp.zeros_like(vT)
    out["end_acc"] = jax.vmap(M.norm)(xT, aT)
    out["v0_err"] = jax.vmap(M.norm)(path[:, 0], vs[:, 0] - prob.start_velocity)
    out["vT_err"] = jax.vmap(M.norm)(xT, vT - v_end)
    return out


def residual(sol, samples: int = 16) -> Report:
    """Check a ``Solution`` against the continuous EL equation and natural boundary conditions.

    Args:
      sol: a ``Solution`` of ``rv.solve`` (or anything with ``problem``, ``path`` and
        ``end_velocity``).
      samples: points per segment for the clearance.

    Returns:
      A ``Report``. Read the EL residual only at a well-converged solution (gradient measure
      ≪ h²); on a discrete minimiser it falls as O(h²).
    """
    prob = sol.problem
    path = jnp.asarray(sol.path)
    if prob.steps < _ONE_SIDED - 1:
        raise ValueError(
            f"steps: the residual's {_ONE_SIDED}-point end stencils need steps >= {_ONE_SIDED - 1}, got {prob.steps}"
        )
    if path.dtype != jnp.float64:
        warnings.warn(
            f"residual: the path is {path.dtype}; the 4th-derivative stencils amplify rounding by ~1/h⁴, "
            "so read these residuals only in float64",
            stacklevel=2,
        )
    v_end = jnp.asarray(sol.end_velocity, path.dtype)
    a = jax.tree.map(np.asarray, _residual_arrays(prob, path, v_end))
    scale = max([float(np.max(t)) for t in a["terms"].values()] + [float(np.max(a["natural"]))])
    scale = scale if scale > 0 else 1.0
    el = a["res"] / scale
    el_nodes = a["res_norm"] / scale
    terms = {k: float(np.max(v)) for k, v in a["terms"].items()}
    terms["no_curvature"] = float(np.max(a["no_r"])) / scale
    boundary = {"start_velocity": float(np.max(a["v0_err"]))}
    case = prob.case
    if case in (1, 2, 3):
        boundary["end_velocity"] = float(np.max(a["vT_err"]))
    if case in (1, 3):
        boundary["tangential_acceleration"] = float(np.max(a["tan_acc"]))
    if case in (3, 4):
        boundary["tangential_jerk"] = float(np.max(a["tan_jerk"]))
    if case == 4:
        boundary["end_acceleration"] = float(np.max(a["end_acc"]))
    if case != 2:
        boundary["end_on_set"] = float(np.max(a["on_set"]))
    end = {
        "position": a["xT"],
        "velocity": a["vT"],
        "acceleration": a["aT"],
        "jerk": a["jT"],
        "shape_term": a["shape"],
    }
    return Report(
        el=el,
        el_max=float(np.max(el_nodes)),
        el_nodes=el_nodes,
        scale=scale,
        terms=terms,
        boundary=boundary,
        end=end,
        clearance=clearance(prob, path, samples),
    )


# -- convergence study --------------------------------------------------------------------


@dataclasses.dataclass
class ConvergenceStudy:
    """Solutions of one problem at several N and how their numbers converge.

    Attributes:
      steps: the N's, increasing.
      rows: one dict per N: "steps", "h", "energy", "status", "iterations", "grad_norm",
        "el_max", every key of ``Report.boundary``, and "path_change" / "energy_change"
        (max node distance / |ΔJ_h| to the next finer N at the common times; None on the
        last row).
      orders: fitted slope of log(quantity) against log(h) for "el_max", "path_change",
        "energy_change" and each boundary residual (None where a quantity is at rounding
        level or not positive).
      solutions, reports: the ``Solution`` and ``Report`` of every N.
    """

    steps: list
    rows: list
    orders: dict
    solutions: list
    reports: list

    def table(self) -> str:
        """The rows and the fitted orders as fixed-width text."""
        keys = ["steps", "energy", "iterations", "grad_norm", "el_max", "path_change", "energy_change"]
        keys += [k for k in self.rows[0] if k not in keys + ["h", "status"]]
        width = {k: max(len(k), 12) for k in keys}
        lines = ["  ".join(k.rjust(width[k]) for k in keys)]
        for r in self.rows:
            cells = []
            for k in keys:
                v = r.get(k)
                if v is None:
                    s = "—"
                elif k in ("steps", "iterations"):
                    s = str(v)
                elif k == "energy":
                    s = f"{v:.10g}"
                else:
                    s = f"{v:.3e}"
                cells.append(s.rjust(width[k]))
            lines.append("  ".join(cells))
        order_cells = []
        for k in keys:
            o = self.orders.get(k)
            order_cells.append(("order" if k == "steps" else ("—" if o is None else f"{o:.2f}")).rjust(width[k]))
        lines.append("  ".join(order_cells))
        return "\n".join(lines)

    def __str__(self):
        return self.table()

    def plot(self, ax=None):
        """Log-log plot of the residuals and changes against h (see ``rv.plot``)."""
        from .plot import plot_convergence

        return plot_convergence(self, ax=ax)


def _fit(h, values, floor=1e-13):
    v = np.asarray([np.nan if x is None else x for x in values], dtype=float)
    ok = np.isfinite(v) & (v > floor)
    if ok.sum() < 2:
        return None
    return float(np.polyfit(np.log(np.asarray(h)[ok]), np.log(v[ok]), 1)[0])


def convergence_study(make_problem, steps, **solve_kwargs) -> ConvergenceStudy:
    """Solve ``make_problem(N)`` for every N in ``steps`` and measure the convergence.

    Args:
      make_problem: N ↦ ``Problem`` with ``steps=N`` (same continuous problem for all N).
      steps: increasing N's, each dividing the next (so that paths compare at common nodes).
      **solve_kwargs: passed to ``rv.solve`` (default ``tol=1e-11``).

    Returns:
      A ``ConvergenceStudy``; ``print(study)`` shows the table, ``study.plot()`` the figure.
    """
    from .solve import solve

    steps = [int(N) for N in steps]
    if len(steps) < 2:
        raise ValueError(f"steps: need at least two values of N, got {steps}")
    for a, b in zip(steps, steps[1:]):
        if not (b > a and b % a == 0):
            raise ValueError(f"steps: each N must divide the next and be smaller, got {steps}")
    solve_kwargs.setdefault("tol", 1e-11)
    solutions, reports = [], []
    for N in steps:
        prob = make_problem(N)
        if prob.steps != N:
            raise ValueError(f"make_problem: make_problem({N}) returned a problem with steps={prob.steps}")
        sol = solve(prob, **solve_kwargs)
        solutions.append(sol)
        reports.append(residual(sol))
    rows = []
    for i, (N, sol, rep) in enumerate(zip(steps, solutions, reports)):
        row = {
            "steps": N,
            "h": float(sol.problem.h),
            "energy": float(sol.energy),
            "status": sol.status,
            "iterations": sol.iterations,
            "grad_norm": sol.grad_norm,
            "el_max": rep.el_max,
            **rep.boundary,
            "path_change": None,
            "energy_change": None,
        }
        if i + 1 < len(steps):
            finer = solutions[i + 1]
            M = sol.problem.manifold
            r = steps[i + 1] // N
            d = jax.vmap(jax.vmap(M.dist))(sol.path, finer.path[:, ::r])
            row["path_change"] = float(jnp.max(d))
            row["energy_change"] = abs(float(finer.energy) - float(sol.energy))
        rows.append(row)
    h = [r["h"] for r in rows]
    quantities = ["el_max", "path_change", "energy_change", *reports[0].boundary]
    orders = {k: _fit(h, [r.get(k) for r in rows]) for k in quantities}
    return ConvergenceStudy(steps, rows, orders, solutions, reports)


__all__ = ["Clearance", "ConvergenceStudy", "Report", "clearance", "convergence_study", "residual"]
