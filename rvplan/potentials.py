"""Artificial potentials: obstacle barriers and agent–agent collision (DESIGN.md §3).

All potentials are one-sided barriers: +∞ where the point is infeasible (inside an obstacle,
agents overlapping), finite and smooth in the free space. Their gradients come from autodiff
only (the paper's hand gradients drop a power; DESIGN.md erratum 3). The infinite branch is
built with a double ``where`` so that gradients stay finite wherever the value is finite.

Obstacles and collision terms act on the *position* of an agent: the leading
``Manifold.position_size`` coordinates (two on SE(2), as in the paper; three on SE(3)), the
point itself elsewhere. ``Cone`` acts on the attitude (SO(3), or SE(3)'s SO(3) factor).

Moving obstacles (``velocity=`` on ``Disk``, ``Ball``, ``Cap``): the centre at time t is
c + t·w on flat spaces and exp_c(t·w) on spheres (w tangent at c). Every evaluation on a path
takes the time of its point (``at``): the nodes' times in J_h, the dense points' times in the
segment test and the certificate, whose Lipschitz bounds add the distance the centre moves
(``motion``: the gaps are 1-Lipschitz in the centre too).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import _pytree
from ._pytree import pytree_dataclass, stack, static_field
from .manifolds import SO3, FlatProduct, Manifold, Sphere
from .manifolds._numerics import inv_sqrt, sum_last, tiny_threshold
from .manifolds._numerics import safe_norm as _safe_norm
from .manifolds.euclidean import quadratic_pair_derivatives
from .manifolds.sphere import antipodal as sphere_antipodal
from .manifolds.sphere import projected as sphere_projected


def barrier_potential(weight, b):
    """weight / b for b > 0, +∞ otherwise (finite gradients on the feasible side)."""
    ok = b > 0
    return jnp.where(ok, weight / jnp.where(ok, b, 1.0), jnp.inf)


def position(M: Manifold, x):
    """The part of a point that obstacles and collisions see."""
    k = M.position_size
    return x if k is None or k == x.shape[-1] else x[..., :k]


def _positions_only(M) -> bool:
    """Whether collisions see only part of a point: the position of SE(2) or SE(3)."""
    return M.position_size is not None and M.position_size < M.point_shape[0]


def c2_cutoff(f, rho, rho0):
    """f(ρ) − its 2nd-order Taylor polynomial at ρ0, for ρ < ρ0; 0 beyond: C² at ρ0.

    Near contact it equals f up to a bounded smooth correction, so the barrier is unchanged;
    beyond the influence distance ρ0 it is exactly zero (Khatib's FIRAS idea, smoothed).
    """
    f0, f1 = jax.jvp(f, (rho0,), (jnp.ones_like(rho0),))
    f2 = jax.jvp(lambda r: jax.jvp(f, (r,), (jnp.ones_like(r),))[1], (rho0,), (jnp.ones_like(rho0),))[1]
    d = rho - rho0
    inside = rho < rho0
    safe = jnp.where(inside, rho, rho0 - 1.0)
    return jnp.where(inside, f(safe) - f0 - f1 * d - 0.5 * f2 * d**2, 0.0)


def _with_derivatives(f, s):
    """f(s), f'(s), f''(s) of a scalar barrier profile."""
    f1 = jax.grad(f)
    return f(s), f1(s), jax.grad(f1)(s)


def _cut_barrier(f, b, b0):
    """f(b) (+∞ for b ≤ 0); with an influence level ``b0`` its C² cut-off, exactly 0 for b ≥ b0."""
    if b0 is None:
        return f(b)
    b0 = jnp.asarray(b0, dtype=b.dtype)
    return jnp.where(b > 0, c2_cutoff(f, b, b0), jnp.inf)


class _Obstacle:
    """Shared behaviour of obstacles: value = barrier potential of the clearance.

    ``cutoff`` (an influence distance, None: the paper's form everywhere) switches to the C²
    cut-off of the paper's potential, exactly zero where the agent is farther than the
    influence distance from the obstacle (``c2_cutoff``); each shape says in which units.
    """

    def of_clearance(self, b):
        """V as a function of the clearance b (convex and decreasing for b > 0)."""
        return _cut_barrier(lambda c: barrier_potential(self.tau, c), b, self.cutoff_level())

    def value(self, M, x):
        return self.of_clearance(self.clearance(M, x))

    def clearance_derivatives(self, M, x, B, D, T, clearance=None):
        """The clearance at x and its gradient (m,) and Hessian (m, m) at z = 0 in the
        coordinates z of R(x, Σ z_k B_k) (R the retraction; D (m, *ps), T (m, m, *ps) its
        derivatives there). Autodiff here; ``Disk`` and ``Cap`` write them out. ``clearance``:
        its value at x where the caller has it (J_h's), returned as it is, or None."""

        def f(z):
            return self.clearance(M, M.retraction(x, jnp.tensordot(z, B, axes=1)))

        z = jnp.zeros(B.shape[0], jnp.result_type(x, B))
        s = self.clearance(M, x) if clearance is None else clearance
        return s, jax.grad(f)(z), jax.hessian(f)(z)

    def barrier_derivatives(self, b):
        """V and its first two derivatives as functions of the clearance, at b."""
        return _with_derivatives(self.of_clearance, b)

    def cutoff_level(self):
        return self.cutoff

    def has_bound(self) -> bool:
        """Whether the obstacle has a 1-Lipschitz gap (``lipschitz_gap``), so that segments
        can be proven clear of it (``rvplan.clearance``)."""
        return True

    def has_segment_minimum(self) -> bool:
        """Whether ``segment_minimum`` gives the exact minimum of the gap along a segment
        (``Cap``, ``Disk`` and ``Ball`` standing still); the others are bounded from the
        segment's ends."""
        return False

    def segment_minimum(self, M, x, y):
        """The minimum of ``lipschitz_gap`` along the geodesic segment x → y, exactly (only
        where ``has_segment_minimum``)."""
        raise TypeError(f"{type(self).__name__} has no closed-form segment minimum")

    def segment_clear(self, M, x, y, margin):
        """Whether ``segment_minimum`` along x → y is above ``margin`` (only where
        ``has_segment_minimum``): the solvers' yes/no test of their trials, which needs no
        minimum's value (``Cap`` decides it without arc tangents)."""
        return self.segment_minimum(M, x, y) > margin

    def check_manifold(self, M):
        pass

    # -- motion -----------------------------------------------------------------------------
    @property
    def moving(self) -> bool:
        """Whether the obstacle moves (a ``velocity`` is given)."""
        return getattr(self, "velocity", None) is not None

    def center_at(self, M, t):
        """The centre at time t: c + t·w (flat; ``Cap`` overrides: exp_c(t·w))."""
        return self.center + t * self.velocity

    def at(self, M, t):
        """The obstacle as it stands at time t (itself where it does not move). A moving
        obstacle needs the time: every caller on a path passes its point's time."""
        if not self.moving:
            return self
        if t is None:
            raise ValueError(f"{type(self).__name__}: a moving obstacle is evaluated without a time")
        return _pytree.replace(self, center=self.center_at(M, jnp.asarray(t, self.center.dtype)), velocity=None)

    def motion(self, dt):
        """How far the centre moves in a time dt (0 for a standing obstacle): the gaps are
        1-Lipschitz in the centre, so a segment's bound subtracts it."""
        if not self.moving:
            return jnp.zeros_like(jnp.asarray(dt))
        return _safe_norm(jnp.sum(self.velocity**2)) * dt


@pytree_dataclass
class Obstacle(_Obstacle):
    """A general obstacle {B ≤ 0}: potential τ / B(x), +∞ where B(x) ≤ 0 (paper form).

    ``cutoff`` is a barrier level B0: the potential is the C² cut-off of τ / B, zero for B ≥ B0.
    ``lipschitz``: a bound L on |B(x) − B(y)| / d(x, y) (d: the manifold's distance) near the
    path; with it the certificate proves segments clear of the obstacle (B / L is
    1-Lipschitz), without it it can only sample them (``Clearance.proven`` is then False).
    """

    tau: jax.Array
    barrier: object = static_field()
    cutoff: object = static_field(default=None)
    lipschitz: object = None

    def clearance(self, M, x):
        """The barrier value (> 0 in free space)."""
        return self.barrier(x)

    def has_bound(self) -> bool:
        return self.lipschitz is not None

    def lipschitz_gap(self, M, x):
        """B(x) / L: positive exactly where ``clearance`` is, 1-Lipschitz in d."""
        return self.barrier(x) / self.lipschitz

    @staticmethod
    def segment_length(M, x, y):
        return M.dist(x, y)


@pytree_dataclass
class Disk(_Obstacle):
    """Disk of radius r at c in the plane; agents of radius d: B = ‖q − c‖² − (d + r)².

    ``cutoff`` ρ0 is an influence distance from the inflated edge: the potential is the C²
    cut-off of τ / B, exactly zero where ‖q − c‖ ≥ d + r + ρ0. ``velocity`` w: the centre
    at time t is c + t·w.
    """

    center: jax.Array
    radius: jax.Array
    tau: jax.Array
    agent_radius: jax.Array = 0.0
    cutoff: object = static_field(default=None)
    velocity: jax.Array | None = None

    def cutoff_level(self):
        if self.cutoff is None:
            return None
        R = self.agent_radius + self.radius
        return (R + self.cutoff) ** 2 - R**2

    def clearance(self, M, x):
        q = position(M, x) - self.center
        return sum_last(q * q) - (self.agent_radius + self.radius) ** 2

    def clearance_derivatives(self, M, x, B, D, T, clearance=None):
        # ‖q − c‖² − R² with q the position: ∇ = 2 ⟨D_q, q − c⟩, ∇² = 2 D_q D_qᵀ + 2 ⟨T_q, q − c⟩
        k = jnp.size(self.center)
        u = position(M, x) - self.center
        Dq, Tq = D[..., :k], T[..., :k]
        grad = 2.0 * sum_last(Dq * u)
        hess = 2.0 * sum_last(Dq[:, None, :] * Dq[None]) + 2.0 * sum_last(Tq * u)
        s = sum_last(u * u) - (self.agent_radius + self.radius) ** 2 if clearance is None else clearance
        return s, grad, hess

    def lipschitz_gap(self, M, x):
        """‖q − c‖ − (d + r): positive exactly where ``clearance`` is, 1-Lipschitz in q."""
        q = position(M, x) - self.center
        return _safe_norm(sum_last(q * q)) - (self.agent_radius + self.radius)

    @staticmethod
    def segment_length(M, x, y):
        """How far q moves along a segment (positions move on straight lines on ℝⁿ and SE(2))."""
        q = position(M, y) - position(M, x)
        return _safe_norm(sum_last(q * q))

    def has_segment_minimum(self) -> bool:
        return not self.moving

    def segment_minimum(self, M, x, y):
        """The least ‖q − c‖ − (d + r) along the segment x → y, in closed form: q moves on
        the straight line q_x + s Δ, closest to c at s = clip(⟨c − q_x, Δ⟩ / ‖Δ‖², 0, 1)."""
        qx = position(M, x)
        delta = position(M, y) - qx
        dd = sum_last(delta * delta)
        s = jnp.clip(sum_last((self.center - qx) * delta) / jnp.where(dd > 0, dd, 1.0), 0.0, 1.0)
        w = qx + s * delta - self.center
        return _safe_norm(sum_last(w * w)) - (self.agent_radius + self.radius)

    def check_manifold(self, M):
        if M.position_size != jnp.size(self.center):
            raise ValueError(
                f"obstacles: Disk needs positions of {jnp.size(self.center)} coordinates (SE2, SE3, "
                f"Euclidean({jnp.size(self.center)})) like its centre, got {M!r}"
            )


@pytree_dataclass
class Ball(Disk):
    """Ball of radius r at c in ℝ³ (agents of radius d): the ``Disk`` of three dimensions,
    B = ‖q − c‖² − (d + r)², moving with ``velocity`` w as c + t·w."""

    def check_manifold(self, M):
        if not (M.position_size == 3 and jnp.size(self.center) == 3):
            raise ValueError(f"obstacles: Ball needs Euclidean(3) or SE3 and a centre of shape (3,), got {M!r}")


@pytree_dataclass
class Cap(_Obstacle):
    """Geodesic cap {θ ≤ r}, θ = d(x, centre), on a sphere: paper's V = τ / (θ − r)².

    The paper's formula is finite inside the cap; rvplan makes it +∞ for θ ≤ r. ``cutoff`` ρ0
    is an influence distance from the cap's edge: the potential is the C² cut-off of
    τ / (θ − r)² in the gap θ − r, exactly zero for θ ≥ r + ρ0. ``velocity`` w (tangent at
    the centre): the centre at time t is exp_c(t·w).
    """

    center: jax.Array
    radius: jax.Array
    tau: jax.Array
    cutoff: object = static_field(default=None)
    velocity: jax.Array | None = None

    def center_at(self, M, t):
        """exp_c(t·w): the centre moves along a great circle at speed ‖w‖."""
        return M.exp(self.center, t * self.velocity)

    def clearance(self, M, x):
        return M.dist(self.center, x) - self.radius

    def lipschitz_gap(self, M, x):
        """θ − r itself: 1-Lipschitz in the geodesic distance."""
        return self.clearance(M, x)

    def clearance_derivatives(self, M, x, B, D, T, clearance=None):
        # θ = arccos p, p = ⟨x, c⟩: θ' = −1/sin θ, θ'' = −cos θ/sin³θ; ∇p = ⟨D, c − x⟩
        # (⟨D, x⟩ = 0), ∇²p = ⟨T, c⟩; sin θ = ‖P_x c‖ without cancellation. At the centre
        # and its antipode θ is not smooth: finite values there (a node at the centre is
        # inside the cap). With the clearance given (J_h's) θ's arctangent is not taken
        # (XLA:CPU's float64 atan2 runs an element at a time, 17.6 ns).
        d = self.center - x
        w = d - sum_last(x * d) * x
        s2 = sum_last(w * w)
        p = sum_last(x * self.center)
        safe = jnp.where(s2 < tiny_threshold(s2.dtype), jnp.ones_like(s2), s2)
        inv_sin = inv_sqrt(safe)
        t1, t2 = -inv_sin, -p * inv_sin / safe
        gp = sum_last(D * d)
        hp = sum_last(T * self.center)
        s = jnp.arctan2(jnp.sqrt(s2), p) - self.radius if clearance is None else clearance
        return s, t1 * gp, t2 * gp[:, None] * gp[None] + t1 * hp

    @staticmethod
    def segment_length(M, x, y):
        return M.dist(x, y)

    def has_segment_minimum(self) -> bool:
        return not self.moving

    def segment_minimum(self, M, x, y):
        """The least θ − r along the great-circle segment x → y, in closed form: with
        φ u = log_x y (‖u‖ = 1), γ(s) = cos(sφ) x + sin(sφ) u and ⟨c, γ(s)⟩ = a cos sφ +
        b sin sφ (a = ⟨c, x⟩, b = ⟨c, u⟩), which on an arc of length φ ≤ π is largest at
        sφ = ψ = atan2(b, a) where 0 < ψ < φ, else at an end. At ψ the angle to the centre
        is the centre's angle to the circle's plane, atan2(‖c − a x − b u‖, √(a² + b²)).
        The arc is the one ``M.exp`` follows (the same log, its antipode convention too)."""
        c = self.center
        v = M.log(x, y)
        phi2 = sum_last(v * v)
        moves = phi2 > tiny_threshold(phi2.dtype)
        phi2 = jnp.where(moves, phi2, 1.0)
        phi = jnp.sqrt(phi2)
        u = v * inv_sqrt(phi2)
        a, b = sum_last(c * x), sum_last(c * u)
        psi = jnp.arctan2(b, a)
        perp = c - a * x - b * u
        inside = moves & (psi > 0) & (psi < phi)
        least = jnp.arctan2(_safe_norm(sum_last(perp * perp)), _safe_norm(a * a + b * b))
        ends = jnp.minimum(self.clearance(M, x), self.clearance(M, y))
        return jnp.where(inside, jnp.minimum(least - self.radius, ends), ends)

    def segment_clear(self, M, x, y, margin):
        """``segment_minimum(M, x, y) > margin`` decided by comparisons, without its five arc
        tangents (a log, ψ, the least angle and the ends' two distances): with ρ = r + margin,
        an end z is clear where its chord to the centre is longer than the angle ρ's,
        ‖c − z‖² > 4 sin²(ρ/2); ψ lies inside the arc where b > 0 and ⟨c, γ⟩' = b cos φ − a sin φ
        < 0 at its end (cos φ = ⟨x, y⟩, sin φ = ‖P_x y‖; the antipode's arc, φ = π, follows
        ``M.log``'s direction as ``segment_minimum`` does), and there the least angle
        atan2(‖perp‖, √(a² + b²)) ≤ π/2 is above ρ where ρ < π/2 and ‖perp‖² > sin²ρ. The same
        quantities as the minimum's (the same ``perp``, ends by chords as accurate as its
        distances); the paper's example's segment test 4× faster."""
        c = self.center
        rho = self.radius + margin
        chord2 = (2.0 * jnp.sin(0.5 * rho)) ** 2
        ends = (sum_last((c - x) ** 2) > chord2) & (sum_last((c - y) ** 2) > chord2) & (rho < jnp.pi)
        w, s2 = sphere_projected(x, y)  # P_x y, without cancellation
        cos_phi = sum_last(x * y)
        antipodal = sphere_antipodal(s2, cos_phi)
        moves = (s2 >= tiny_threshold(s2.dtype)) | antipodal
        fallback = jax.lax.stop_gradient(M._default_direction(x))
        u = jnp.where(antipodal, fallback, w * inv_sqrt(jnp.where(moves & ~antipodal, s2, 1.0)))
        sin_phi = jnp.where(antipodal, 0.0, jnp.sqrt(s2))
        cos_phi = jnp.where(antipodal, -1.0, cos_phi)
        a, b = sum_last(c * x), sum_last(c * u)
        inside = moves & (b > 0) & (b * cos_phi - a * sin_phi < 0)
        perp = c - a * x - b * u
        arc = (rho < 0.5 * jnp.pi) & (sum_last(perp * perp) > jnp.sin(rho) ** 2)
        return ends & (~inside | arc)

    def of_clearance(self, gap):
        return _angular_barrier(self.tau, gap, self.cutoff)

    def check_manifold(self, M):
        if not isinstance(M, Sphere):
            raise ValueError(f"obstacles: Cap needs a Sphere, got {M!r}")


def _angular_barrier(tau, gap, cutoff):
    """The paper's cap form τ / g² of an angular gap g (+∞ for g ≤ 0), with the C² cut-off
    at the influence angle ``cutoff`` (None: none)."""

    def paper(g):
        return barrier_potential(tau, jnp.where(g > 0, g, 0.0) ** 2)

    return _cut_barrier(paper, gap, cutoff)


@pytree_dataclass
class Cone(_Obstacle):
    """Attitude keep-out cone on SO(3): the body-fixed boresight b, seen in the inertial
    frame as R·b, must stay at an angle ≥ α (``half_angle``) from the inertial direction s
    (the classic spacecraft reorientation with a sun keep-out zone). V = τ / (θ − α)² with
    θ = ∠(R b, s), the cap's form (+∞ inside the cone); ``cutoff`` an influence angle beyond
    the edge (the C² cut-off form, exactly 0 for θ ≥ α + cutoff).

    The gap θ − α is 1-Lipschitz in SO(3)'s distance (the rotation angle: R b moves by at
    most the angle R turns through), so segments are proven clear of the cone as of a cap.
    ``boresight`` and ``direction`` are unit vectors (3,).
    """

    boresight: jax.Array
    direction: jax.Array
    half_angle: jax.Array
    tau: jax.Array
    cutoff: object = static_field(default=None)

    def clearance(self, M, x):
        u = _rotation(M, x) @ self.boresight
        cross = jnp.cross(u, self.direction)
        # θ by atan2 of |u × s| and u · s: accurate near 0 and π, a finite gradient at both
        return jnp.arctan2(_safe_norm(sum_last(cross * cross)), sum_last(u * self.direction)) - self.half_angle

    def lipschitz_gap(self, M, x):
        return self.clearance(M, x)

    @staticmethod
    def segment_length(M, x, y):
        """The angle the rotation turns through (on SE(3): its SO(3) factor's distance)."""
        return SO3().dist(_rotation(M, x), _rotation(M, y))

    def of_clearance(self, gap):
        return _angular_barrier(self.tau, gap, self.cutoff)

    def check_manifold(self, M):
        if _rotation_factor(M) is None:
            raise ValueError(f"obstacles: Cone needs SO3 or a product with an SO3 factor (SE3), got {M!r}")


def _rotation_factor(M):
    """Which factor of a packed product is SO(3) (None if none); -1 for SO(3) itself."""
    if isinstance(M, SO3):
        return -1
    if isinstance(M, FlatProduct):
        return next((i for i, f in enumerate(M.product.factors) if isinstance(f, SO3)), None)
    return None


def _rotation(M, x):
    """The rotation matrix of a point of SO(3) or of a packed product with an SO(3) factor."""
    i = _rotation_factor(M)
    return x if i == -1 else M.factor_part(x, i)


@pytree_dataclass
class Collision:
    """Pairwise V = σ / (d_ij² − (2d)²)^p; geodesic d_ij (plane distance of positions on SE(2)).

    With ``cutoff=ρ0`` the C² cut-off version (exactly 0 for d_ij ≥ ρ0) is used instead.
    """

    sigma: jax.Array
    radius: jax.Array = 0.0
    power: float = static_field(default=1.0)
    cutoff: object = static_field(default=None)

    def sqdist(self, M, x, y):
        if _positions_only(M):
            q = position(M, x) - position(M, y)
            return sum_last(q * q)
        return M.sqdist(x, y)

    def gap(self, M, x, y):
        """d_ij² − (2d)²: positive when the pair is apart."""
        return self.gap_of_sqdist(self.sqdist(M, x, y))

    def gap_of_sqdist(self, sq):
        """The gap of a pair d_ij² = sq apart."""
        return sq - (2.0 * self.radius) ** 2

    def gap_derivatives(self, M, x, bx, y, by, sqdist=None):
        """The gap's gradient (2, m) and Hessian (2, m, 2, m) in the pair's tangent coordinates
        (``Manifold.sqdist_derivatives``; on SE(2) those of the plane distance). ``sqdist``:
        the pair's ``sqdist`` where the caller has it (J_h's), or None."""
        if _positions_only(M):  # positions move linearly in the flat coordinates (SE(2), SE(3))
            k, D = M.position_size, M.point_shape[0]
            w = jnp.asarray([1.0] * k + [0.0] * (D - k), dtype=jnp.result_type(x, bx))
            return quadratic_pair_derivatives(x, bx, y, by, w)
        return M.sqdist_derivatives(x, bx, y, by, sqdist=sqdist)

    def _profile(self, s):
        ok = s > 0
        # a whole power (the default 1) as an integer power: multiplications, where a real
        # exponent is exp(p log s) in every kernel it and its derivatives enter
        p = int(self.power) if float(self.power).is_integer() else self.power
        return jnp.where(ok, self.sigma / jnp.where(ok, s, 1.0) ** p, jnp.inf)

    def of_gap(self, s):
        """V as a function of the gap s = d_ij² − (2d)² (convex and decreasing for s > 0)."""
        if self.cutoff is None:
            return self._profile(s)
        s0 = jnp.asarray(self.cutoff, dtype=s.dtype) ** 2 - (2.0 * self.radius) ** 2
        return jnp.where(s > 0, c2_cutoff(self._profile, s, s0), jnp.inf)

    def value(self, M, x, y):
        return self.of_gap(self.gap(M, x, y))

    def barrier_derivatives(self, s):
        """V and its first two derivatives as functions of the gap, at s."""
        return _with_derivatives(self.of_gap, s)


def obstacle_groups(obstacles):
    """Obstacles of one kind (same type and static fields) stacked leaf by leaf, so that each
    kind is evaluated by one vmapped expression however many obstacles it has (smaller
    programs, faster compiles)."""
    groups = {}
    for ob in obstacles:
        groups.setdefault(jax.tree.structure(ob), []).append(ob)
    return [stack(g) for g in groups.values()]


def obstacles_value(M, obstacles, x, t=None):
    """Σ over obstacles of their potential at x at time t (+∞ inside any; t: only moving
    obstacles need it)."""
    total = jnp.zeros((), x.dtype)
    for g in obstacle_groups(obstacles):
        total = total + jnp.sum(jax.vmap(lambda ob: ob.at(M, t).value(M, x))(g))
    return total


def group_segment_bounds(M, group, path, times=None):
    """Lower bounds of one obstacle group's 1-Lipschitz gaps along every segment: (o, n, N).

    For a gap g that is 1-Lipschitz in the distance a constant-speed segment of length δ
    covers, g ≥ (g(x_k) + g(x_{k+1}) − δ) / 2 along the whole segment (triangle
    inequality from both ends); a positive bound proves the segment clear of that obstacle.
    A moving obstacle's gaps are taken where it stands at the nodes' ``times`` (N + 1,), and
    δ adds the distance its centre moves over the segment (the gap is 1-Lipschitz in it).
    A group with ``has_segment_minimum`` (standing caps, disks, balls) gives the exact minima
    instead: the tightest bound there is, so nothing it does not settle is clear.
    """
    if group.has_segment_minimum():
        per = lambda ob: jax.vmap(jax.vmap(lambda x, y: ob.segment_minimum(M, x, y)))(path[:, :-1], path[:, 1:])  # noqa: E731
        return jax.vmap(per)(group)
    moving = group.moving
    at = (lambda ob, k: ob.at(M, times[k])) if moving else (lambda ob, k: ob)  # noqa: E731
    nodes = jnp.arange(path.shape[1])

    def gaps_of(ob):
        return jax.vmap(lambda p: jax.vmap(lambda x, k: at(ob, k).lipschitz_gap(M, x))(p, nodes))(path)

    gaps = jax.vmap(gaps_of)(group)  # (o, n, N + 1)
    length = type(group).segment_length  # one per kind: it depends on the space only
    lengths = jax.vmap(jax.vmap(lambda x, y: length(M, x, y)))(path[:, :-1], path[:, 1:])[None]
    if moving:
        lengths = lengths + jax.vmap(lambda ob: ob.motion(jnp.diff(times)))(group)[:, None, :]
    return 0.5 * (gaps[:, :, :-1] + gaps[:, :, 1:] - lengths)


def group_segments_clear(M, group, path, margin):
    """Whether every obstacle of a standing group (``has_segment_minimum``) has its gap above
    ``margin`` along every segment (``segment_clear``): (o, n, N) booleans."""
    per = lambda ob: jax.vmap(jax.vmap(lambda x, y: ob.segment_clear(M, x, y, margin)))(path[:, :-1], path[:, 1:])  # noqa: E731
    return jax.vmap(per)(group)


def obstacles_clearance(M, obstacles, x, t=None):
    """The smallest clearance of x at time t over the obstacles (+∞ without any)."""
    best = jnp.asarray(jnp.inf, x.dtype)
    for g in obstacle_groups(obstacles):
        best = jnp.minimum(best, jnp.min(jax.vmap(lambda ob: ob.at(M, t).clearance(M, x))(g)))
    return best


def any_moving(obstacles) -> bool:
    """Whether some obstacle moves (its evaluations need times)."""
    return any(ob.moving for ob in obstacles)


__all__ = [
    "obstacles_value",
    "obstacles_clearance",
    "Obstacle",
    "Disk",
    "Ball",
    "Cap",
    "Cone",
    "Collision",
    "barrier_potential",
    "position",
    "c2_cutoff",
]
