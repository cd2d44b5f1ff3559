"""Problem data: agents, boundary cases, potentials, validated on construction.

Boundary cases (DESIGN.md §1), decided per agent from what is given:

=====  ==============================  ===========================================
case   given                           unknown at T
=====  ==============================  ===========================================
2      ``end`` and ``end_velocity``     nothing
1      ``end`` and ``end_set``          ẋ(T) ∈ T S
3      ``end_set``                      x(T) ∈ S and ẋ(T) ∈ T S
4      ``end_set``, ``free_end_velocity=True`` (or ``end`` alone, S = {end})
                                        x(T) ∈ S, ẋ(T) free (no a_N term)
=====  ==============================  ===========================================

Agents of one problem may differ in case and in the kind of end set. The programs stay
vectorised over agents: ``Problem.cases`` is static, a branch that every agent takes is the
only one compiled (``agents_in`` is then True or False), and where the agents differ each
per-agent choice is a ``jnp.where`` over a constant mask (``pick``). End sets of different
kinds are held together as one ``sets.Mixed`` (each agent's kind an index into one stacked
set per kind); a fixed-end agent (case 2) among agents with sets gets S = {end}.
"""

from __future__ import annotations

import dataclasses
import inspect

import jax
import jax.numpy as jnp
import numpy as np

from . import _pytree
from ._programs import program
from ._pytree import is_concrete, pytree_dataclass, static_field
from .manifolds import FlatProduct, Manifold, Product
from .neighbors import closest_pair
from .potentials import Cap, Collision, Cone, Disk, Obstacle, any_moving
from .sets import EndSet, LevelSet, Mixed, Point


@dataclasses.dataclass
class Agent:
    """Boundary data of one agent (see the module docstring for the cases)."""

    start: object
    start_velocity: object
    end: object = None
    end_velocity: object = None
    end_set: EndSet | None = None
    free_end_velocity: bool = False

    @property
    def case(self) -> int:
        has_end, has_vel, has_set = self.end is not None, self.end_velocity is not None, self.end_set is not None
        if has_end and has_vel and not has_set:
            return 2
        if has_end and has_set and not has_vel:
            if self.free_end_velocity:
                raise ValueError("agents: free_end_velocity with a fixed end: give end alone (case 4, S = {end})")
            return 1
        if has_set and not has_end and not has_vel:
            return 4 if self.free_end_velocity else 3
        if has_end and not has_vel and not has_set:
            return 4
        raise ValueError(
            "agents: give end + end_velocity (case 2), end + end_set (case 1), end_set (case 3), "
            "end_set + free_end_velocity=True (case 4) or end alone (case 4 with S = {end}); "
            f"got end={'set' if has_end else None}, end_velocity={'set' if has_vel else None}, "
            f"end_set={type(self.end_set).__name__ if has_set else None}"
        )


def _first_false(ok):
    """Index of the first False in a boolean array (None if all are True)."""
    ok = np.asarray(ok)
    bad = np.flatnonzero(~ok)
    return int(bad[0]) if bad.size else None


@pytree_dataclass(init=False, eq=False, repr=False)
class Problem:
    """The discrete planning problem of DESIGN.md §2.

    Args:
      manifold: the configuration manifold M of every agent.
      agents: list of ``Agent``.
      horizon: final time T > 0.
      steps: number of time steps N ≥ 4 (N + 1 nodes).
      kappa: weight κ ≥ 0 of the velocity term.
      obstacles: list of ``Obstacle``, ``Disk``, ``Ball``, ``Cap`` (standing, or moving with
        a ``velocity``).
      collision: ``Collision`` or None.
      potential: optional user potential ``V(X)`` or ``V(X, t)`` (a second positional
        parameter without a default gets the time), X of shape (n_agents, *point_shape).

    Agent data are stacked on construction: ``start``, ``start_velocity``, ``end``,
    ``end_velocity`` have shape (n_agents, *point_shape) (zeros where a case leaves them
    unused) and ``end_set`` is the agents' sets stacked leaf by leaf (a ``sets.Mixed`` where
    their kinds differ; None where every agent is in case 2). ``cases`` holds each agent's
    boundary case; ``case`` is the one they share, or None.
    """

    manifold: Manifold = static_field()
    start: jax.Array
    start_velocity: jax.Array
    end: jax.Array
    end_velocity: jax.Array
    end_set: object
    horizon: jax.Array
    kappa: jax.Array
    obstacles: tuple
    collision: object
    steps: int = static_field()
    cases: tuple = static_field()
    potential: object = static_field()
    case_flags: object = None  # (n, 4) one-hot of the cases where ``cases`` are None (see agents_in)

    def __init__(
        self,
        manifold,
        agents,
        horizon,
        steps,
        kappa=0.0,
        obstacles=(),
        collision=None,
        potential=None,
    ):
        M = manifold
        if not isinstance(M, Manifold):
            raise ValueError(f"manifold: expected an rvplan manifold, got {type(M).__name__}")
        agents = list(agents)
        if not agents or not all(isinstance(a, Agent) for a in agents):
            raise ValueError("agents: expected a non-empty list of rv.Agent")
        if isinstance(M, Product):  # the planner computes with packed points (FlatProduct)
            agents = [_packed_agent(M, a, i) for i, a in enumerate(agents)]
            M = M.flat()
        if int(steps) != steps or steps < 4:
            raise ValueError(f"steps: need an integer N >= 4, got {steps!r}")
        cases = tuple(a.case for a in agents)
        dtype = jnp.result_type(float)
        concrete = is_concrete([(a.start, a.start_velocity, a.end, a.end_velocity, a.end_set) for a in agents])

        def stack(name, values):
            """The agents' values stacked (n, *point_shape): with numpy where concrete (an
            eager jnp op would compile a small program the first time it is used)."""
            arrs = []
            for i, v in enumerate(values):
                if v is None:
                    arrs.append(np.zeros(M.point_shape, dtype))
                    continue
                a = np.asarray(v, dtype=jnp.result_type(v, dtype)) if concrete else jnp.asarray(v)
                if a.shape != tuple(M.point_shape):
                    raise ValueError(f"agents[{i}].{name}: expected shape {tuple(M.point_shape)}, got {a.shape}")
                arrs.append(a)
            return jax.device_put(np.stack(arrs)) if concrete else jnp.stack(arrs)

        sets = []
        for i, (a, case) in enumerate(zip(agents, cases)):
            s = a.end_set
            if case in (2, 4) and s is None:  # S = {end}: a case-2 agent's only among agents with sets
                s = Point(a.end)
            if not isinstance(s, EndSet):
                raise ValueError(f"agents[{i}].end_set: expected an rvplan end set, got {type(s).__name__}")
            try:
                s.check_manifold(M)
            except ValueError as e:
                raise ValueError(f"agents[{i}].{e}") from None
            if concrete and case != 2:  # before stacking: sets of one kind must agree in shape
                if not all(np.all(np.isfinite(np.asarray(leaf))) for leaf in jax.tree.leaves(s)):
                    raise ValueError(f"agents[{i}].end_set: contains NaN or inf")
                try:
                    s.check_values(M)
                except ValueError as e:
                    raise ValueError(f"agents[{i}].{e}") from None
            sets.append(s)
        if all(c == 2 for c in cases):
            end_set = None
        elif len({jax.tree.structure(s) for s in sets}) == 1:
            end_set = _pytree.stack(sets)
        else:
            end_set = Mixed.of(sets)

        _pytree.set_fields(
            self,
            manifold=M,
            start=stack("start", [a.start for a in agents]),
            start_velocity=stack("start_velocity", [a.start_velocity for a in agents]),
            end=stack("end", [a.end if c in (1, 2) else None for a, c in zip(agents, cases)]),
            end_velocity=stack("end_velocity", [a.end_velocity for a in agents]),
            end_set=end_set,
            horizon=_scalar(horizon, dtype),
            kappa=_scalar(kappa, dtype),
            obstacles=_on_device(tuple(obstacles), Obstacle | Disk | Cap | Cone),
            collision=_on_device(collision, Collision),
            steps=int(steps),
            cases=cases,
            potential=potential,
            case_flags=None,
        )
        if is_concrete((self.start, self.end, self.horizon, self.kappa, self.obstacles, collision)):
            self._validate(agents)

    def replace(self, **changes):
        """A copy with some array fields replaced (no re-validation)."""
        arrays = {f.name for f in dataclasses.fields(self) if not f.metadata.get("static", False)}
        for k in changes:
            if k not in arrays:
                raise ValueError(f"replace: {k!r} is not an array field of Problem")
        if "obstacles" in changes:  # as the constructor holds them (one program per structure)
            changes["obstacles"] = _on_device(tuple(changes["obstacles"]), Obstacle | Disk | Cap | Cone)
        if "collision" in changes:
            changes["collision"] = _on_device(changes["collision"], Collision)
        return _pytree.replace(self, **changes)

    def __repr__(self):
        case = self.case if self.case is not None else "mixed " + "".join(map(str, self.cases))
        return (
            f"Problem({self.manifold!r}, {self.n_agents} agents, steps={self.steps}, case={case}, "
            f"{len(self.obstacles)} obstacles, collision={'yes' if self.collision is not None else 'no'})"
        )

    # -- derived quantities ---------------------------------------------------------------
    @property
    def n_agents(self) -> int:
        return self.start.shape[0]

    @property
    def case(self):
        """The agents' boundary case where they share one, else None (see ``cases``)."""
        return self.cases[0] if len(set(self.cases)) == 1 else None

    def agents_in(self, *cases):
        """Whether each agent's case is one of ``cases``: True or False where all agents
        agree (static: a program holds that branch only), else a (n_agents,) bool numpy array
        (a constant mask for ``pick``). A problem whose ``cases`` are None carries them as
        arrays, ``case_flags`` (n, 4) (one agent's problem vmapped over agents of several
        cases: Newton–CG's per-agent systems); the flags are then traced."""
        if self.case_flags is not None:
            return jnp.any(self.case_flags[:, np.array(cases) - 1], axis=-1)
        flags = self.agent_mask(*cases)
        return True if flags.all() else False if not flags.any() else flags

    def agent_mask(self, *cases):
        """(n_agents,) bool numpy array: whether each agent's case is one of ``cases``."""
        return np.isin(np.array(self.cases), cases)

    @property
    def has_end_sets(self) -> bool:
        """Whether any agent has an end set (not every agent in case 2)."""
        return self.end_set is not None

    @property
    def h(self):
        return self.horizon / self.steps

    @property
    def times(self):
        if isinstance(self.horizon, jax.core.Tracer):
            return jnp.linspace(0.0, 1.0, self.steps + 1, dtype=self.horizon.dtype) * self.horizon
        # concrete: on the host (an op-by-op linspace would compile two small programs)
        return jax.device_put(_unit_times(self) * np.asarray(self.horizon))

    @property
    def space(self) -> Manifold:
        """The manifold as given: a ``Product`` where the planner computes with its packed
        form ``manifold`` (``FlatProduct``), else ``manifold`` itself."""
        return self.manifold.product if isinstance(self.manifold, FlatProduct) else self.manifold

    def unpacked(self, x):
        """Points, tangents or paths (…, D) of a product as the tuples of its factors (each
        (…, *factor_shape)); anything else as it is."""
        return self.manifold.product.unpack(x) if isinstance(self.manifold, FlatProduct) else x

    @property
    def potential_takes_time(self) -> bool:
        """Whether the user potential is ``V(X, t)``."""
        return self.potential is not None and _takes_time(self.potential)

    @property
    def time_dependent(self) -> bool:
        """Whether V depends on time (a moving obstacle or ``V(X, t)``): its evaluations then
        carry the nodes' times."""
        return self.potential_takes_time or any_moving(self.obstacles)

    @property
    def path_shape(self) -> tuple:
        """Shape of a path: (n_agents, steps + 1, *point_shape)."""
        return (self.n_agents, self.steps + 1, *self.manifold.point_shape)

    @property
    def end_dim(self) -> int:
        """The largest dimension of the agents' end sets S (0 in case 2)."""
        if self.end_set is None:
            return 0
        S = jax.tree.map(lambda leaf: leaf[0], self.end_set)
        return S.dim(self.manifold)

    def end_set_one(self, i=0):
        """The end set of agent i (unstacked; of its own kind where the kinds are mixed; S = {end}
        for a case-2 agent among agents with sets; None where no agent has one)."""
        if self.end_set is None:
            return None
        S = jax.tree.map(lambda leaf: leaf[i], self.end_set)
        return S.member() if isinstance(S, Mixed) else S

    # -- validation -----------------------------------------------------------------------
    def _validate(self, agents):
        """Every check of the problem's data, raising a ValueError that names the field. The
        checks of single values run in numpy; the geometric ones (points on M, tangency, end
        sets, obstacles and pairs at the fixed points) come from one compiled program
        (``_geometry``), whose entry the disk cache keeps."""
        M = self.manifold
        for name in ("horizon", "kappa"):
            if np.ndim(getattr(self, name)) != 0:
                raise ValueError(f"{name}: must be a scalar, got shape {np.shape(getattr(self, name))}")
        if self.potential is not None and not callable(self.potential):
            raise ValueError(f"potential: must be a callable V(X) or V(X, t), got {type(self.potential).__name__}")
        if not np.isfinite(float(self.horizon)) or not float(self.horizon) > 0:
            raise ValueError(f"horizon: must be a finite number > 0, got {float(self.horizon)}")
        if not np.isfinite(float(self.kappa)) or float(self.kappa) < 0:
            raise ValueError(f"kappa: must be finite and >= 0, got {float(self.kappa)}")
        for i, a in enumerate(agents):
            for name in ("start", "start_velocity", "end", "end_velocity"):
                v = getattr(a, name)
                if v is not None and not np.all(np.isfinite(np.asarray(v, dtype=float))):
                    raise ValueError(f"agents[{i}].{name}: contains NaN or inf")
        for j, ob in enumerate(self.obstacles):
            if not isinstance(ob, Obstacle | Disk | Cap | Cone):
                kinds = "rv.Obstacle, rv.Disk, rv.Ball, rv.Cap or rv.Cone"
                raise ValueError(f"obstacles[{j}]: expected {kinds}, got {type(ob).__name__}")
            ob.check_manifold(M)
            if not all(np.all(np.isfinite(np.asarray(leaf))) for leaf in jax.tree.leaves(ob)):
                raise ValueError(f"obstacles[{j}]: contains NaN or inf")
            if not float(ob.tau) > 0:
                raise ValueError(f"obstacles[{j}].tau: must be > 0, got {float(ob.tau)}")
            if isinstance(ob, Obstacle) and ob.lipschitz is not None and not float(ob.lipschitz) > 0:
                raise ValueError(f"obstacles[{j}].lipschitz: must be > 0, got {float(ob.lipschitz)}")
            if isinstance(ob, Disk | Cap) and not float(ob.radius) >= 0:
                raise ValueError(f"obstacles[{j}].radius: must be >= 0, got {float(ob.radius)}")
            if isinstance(ob, Cone):
                for name in ("boresight", "direction"):
                    v = np.asarray(getattr(ob, name), dtype=float)
                    if v.shape != (3,) or abs(np.linalg.norm(v) - 1.0) > 1e-6:
                        raise ValueError(f"obstacles[{j}].{name}: must be a unit vector of shape (3,), got {v}")
                if np.ndim(ob.half_angle) != 0 or not 0.0 <= float(ob.half_angle) < np.pi:
                    raise ValueError(f"obstacles[{j}].half_angle: must be a scalar in [0, π), got {ob.half_angle}")
            if isinstance(ob, Disk | Cap) and ob.moving and np.shape(ob.velocity) != np.shape(ob.center):
                raise ValueError(
                    f"obstacles[{j}].velocity: expected the centre's shape {np.shape(ob.center)}, "
                    f"got {np.shape(ob.velocity)}"
                )
        col = self.collision
        if col is not None:
            if not isinstance(col, Collision):
                raise ValueError(f"collision: expected rv.Collision, got {type(col).__name__}")
            if not float(col.sigma) > 0:
                raise ValueError(f"collision.sigma: must be > 0, got {float(col.sigma)}")
            if not float(col.radius) >= 0:
                raise ValueError(f"collision.radius: must be >= 0, got {float(col.radius)}")
            if not float(col.power) > 0:
                raise ValueError(f"collision.power: must be > 0, got {col.power}")
            if col.cutoff is not None and not float(col.cutoff) > 2 * float(col.radius):
                raise ValueError(f"collision.cutoff: must exceed 2 * radius, got {col.cutoff}")
        g = jax.tree.map(np.asarray, _geometry(self))
        first_bad = _first_false
        fixed_end, with_set = self.agent_mask(1, 2), ~self.agent_mask(2)
        if (i := first_bad(g["start_on"])) is not None:
            raise ValueError(f"agents[{i}].start: not a point of {M!r}")
        if (i := first_bad(g["start_tangent"])) is not None:
            raise ValueError(f"agents[{i}].start_velocity: not tangent to {M!r} at start")
        if (i := first_bad(g["end_on"] | ~fixed_end)) is not None:
            raise ValueError(f"agents[{i}].end: not a point of {M!r}")
        if (i := first_bad(g["end_tangent"] | with_set)) is not None:
            raise ValueError(f"agents[{i}].end_velocity: not tangent to {M!r} at end")
        if self.has_end_sets and (i := first_bad((g["end_violation"] <= 1e-6) | ~self.agent_mask(1))) is not None:
            viol = g["end_violation"][i]
            raise ValueError(f"agents[{i}].end: not on its end_set (constraint violation {viol:.3g})")
        if self.has_end_sets:
            # S must meet M: projecting the start onto S has to land on S
            meets = (g["meet_violation"] <= 1e-6) & g["meet_on"]
            if (i := first_bad(meets | ~with_set)) is not None:
                raise ValueError(
                    f"agents[{i}].end_set: does not meet {M!r} (projecting the start onto it leaves a "
                    f"constraint violation {g['meet_violation'][i]:.3g})"
                )
        fixed = ["start"] + (["end"] if fixed_end.any() else [])
        given = {"start": np.ones(self.n_agents, bool), "end": fixed_end}  # whose points are given
        for j, ob in enumerate(self.obstacles):
            if isinstance(ob, Cap) and not bool(g["centers_on"][j]):
                raise ValueError(f"obstacles[{j}].center: not a point of {M!r}")
            if isinstance(ob, Cap) and not bool(g["velocities_tangent"][j]):
                raise ValueError(f"obstacles[{j}].velocity: not tangent to {M!r} at the centre")
            for name in fixed:
                if (i := first_bad((g[f"{name}_clearance"][j] > 0) | ~given[name])) is not None:
                    raise ValueError(f"agents[{i}].{name}: inside obstacles[{j}]")
        if col is not None and self.n_agents > 1:
            for name in fixed:
                if f"{name}_pair" not in g:  # fewer than two fixed ends
                    continue
                i, k = (int(v) for v in g[f"{name}_pair"])
                if not g[f"{name}_gap"] > 0:
                    raise ValueError(f"agents[{i}].{name} and agents[{k}].{name}: in collision")


def _on_device(data, kind):
    """Concrete obstacles or collision data with their leaves on the device (numpy arrays and
    Python numbers as jax arrays, so that every problem of a structure shares one program);
    anything else (traced, or not rvplan's: validation says what is wrong) as it is.

    Python numbers become arrays of the default float type and weakly typed arrays (jnp of
    Python numbers) strongly typed ones: a weak type is part of a program's key, so
    ``Cap(c, 0.8, 1.0)`` and the same cap with its τ computed by jnp (as under ``jax.grad``)
    would otherwise compile two programs."""
    items = data if isinstance(data, tuple) else (data,)
    if data is None or not all(isinstance(x, kind) for x in items) or not is_concrete(data):
        return data
    dtype = jnp.result_type(float)

    def strong(x):
        if isinstance(x, (int, float)) and not isinstance(x, bool):
            return np.asarray(x, dtype)
        return np.asarray(x) if getattr(x, "weak_type", False) else x

    return jax.device_put(jax.tree.map(strong, data))


def _scalar(value, dtype):
    """A scalar field as an array: with numpy where concrete (no eager jnp op)."""
    if is_concrete(value):
        return jax.device_put(np.asarray(value, dtype=jnp.result_type(value, dtype)))
    return jnp.asarray(value, dtype=jnp.result_type(value, dtype))


@program(once=True)
def _geometry(prob):
    """The geometric quantities ``Problem._validate`` checks, in one program: whether the
    fixed points lie on M and the velocities are tangent, end-set violations, the projection
    of the starts onto S, obstacle clearances at the fixed points, and the closest pair of
    agents at the start and at a fixed end."""
    M = prob.manifold
    on = jax.vmap(lambda x: M.belongs(x, atol=1e-6))
    tangent = jax.vmap(lambda x, v: M.is_tangent(x, v, atol=1e-6))
    out = {
        "start_on": on(prob.start),
        "start_tangent": tangent(prob.start, prob.start_velocity),
        "end_on": on(prob.end),
        "end_tangent": tangent(prob.end, prob.end_velocity),
    }
    if prob.has_end_sets:
        S = prob.end_set
        out["end_violation"] = jax.vmap(lambda s, x: s.violation(M, x))(S, prob.end)
        y = jax.vmap(lambda s, x: s.project(M, x, iterations=30))(S, prob.start)
        out["meet_violation"] = jax.vmap(lambda s, x: s.violation(M, x))(S, y)
        out["meet_on"] = on(y)
    fixed_end = np.flatnonzero(prob.agent_mask(1, 2))  # the agents whose end is given
    fixed = ["start"] + (["end"] if fixed_end.size else [])
    if prob.obstacles:
        cap = [isinstance(ob, Cap) for ob in prob.obstacles]
        true = jnp.asarray(True)
        out["centers_on"] = jnp.stack(
            [M.belongs(ob.center, atol=1e-6) if c else true for ob, c in zip(prob.obstacles, cap)]
        )
        out["velocities_tangent"] = jnp.stack(
            [M.is_tangent(ob.center, ob.velocity, atol=1e-6) if c and ob.moving else true
             for ob, c in zip(prob.obstacles, cap)]
        )  # fmt: skip
        when = {"start": 0.0, "end": prob.horizon}  # where a moving obstacle stands then
        for name in fixed:
            points = getattr(prob, name)
            out[f"{name}_clearance"] = jnp.stack(
                [jax.vmap(lambda x, ob=ob: ob.at(M, when[name]).clearance(M, x))(points) for ob in prob.obstacles]
            )
    if prob.collision is not None and prob.n_agents > 1:
        out["start_pair"], out["start_gap"] = closest_pair(M, prob.collision, prob.start)
        if fixed_end.size == prob.n_agents:
            out["end_pair"], out["end_gap"] = closest_pair(M, prob.collision, prob.end)
        elif fixed_end.size > 1:  # among the agents whose end is given (indices back to all agents')
            pair, out["end_gap"] = closest_pair(M, prob.collision, prob.end[fixed_end])
            out["end_pair"] = jnp.asarray(fixed_end)[pair]
    return out


def _packed_agent(P, agent, i):
    """An agent of a ``Product`` with its points and velocities packed into flat vectors
    (numpy where concrete: no eager jnp op); a ValueError naming the field otherwise."""

    def pack(name, x):
        if x is None:
            return None
        if not isinstance(x, (tuple, list)) or len(x) != len(P.factors):
            raise ValueError(
                f"agents[{i}].{name}: expected a tuple of {len(P.factors)} arrays, one per factor of {P!r}"
            )
        shapes = tuple(np.shape(xi) for xi in x)
        if shapes != tuple(tuple(s) for s in P.point_shape):
            raise ValueError(f"agents[{i}].{name}: expected shapes {P.point_shape}, got {shapes}")
        if is_concrete(x):
            return np.concatenate([np.asarray(xi, dtype=jnp.result_type(xi, float)).reshape(-1) for xi in x])
        return P.pack(x)

    end_set = agent.end_set
    if isinstance(end_set, Point):
        end_set = Point(pack("end_set", end_set.p))
    elif isinstance(end_set, LevelSet):
        if end_set.manifold != P:
            raise ValueError(
                f"agents[{i}].end_set: LevelSet was built on {end_set.manifold!r}, the problem is on {P!r}"
            )
        end_set = LevelSet(P.flat(), _OnFactors(P, end_set.fn))
    elif end_set is not None:
        raise ValueError(
            f"agents[{i}].end_set: on {P!r} an end set is an rv.Point or an rv.LevelSet of the product, "
            f"got {type(end_set).__name__}"
        )
    return dataclasses.replace(
        agent, start=pack("start", agent.start), start_velocity=pack("start_velocity", agent.start_velocity),
        end=pack("end", agent.end), end_velocity=pack("end_velocity", agent.end_velocity), end_set=end_set,
    )  # fmt: skip


@dataclasses.dataclass(frozen=True)
class _OnFactors:
    """A level-set function of a product's tuples, called on packed points (hashable by the
    product and the function, so that equal sets share programs)."""

    product: Product
    fn: object

    def __call__(self, x):
        return self.fn(self.product.unpack(x))


def _takes_time(potential) -> bool:
    """Whether a user potential is V(X, t): a second positional parameter without a default
    (or ``*args``)."""
    try:
        params = list(inspect.signature(potential).parameters.values())
    except (TypeError, ValueError):  # no signature to read (some builtins): V(X)
        return False
    positional = [p for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    required = [p for p in positional if p.default is p.empty]
    return len(required) >= 2 or (len(positional) < 2 and any(p.kind == p.VAR_POSITIONAL for p in params))


def pick(flag, a, b):
    """Per agent a where ``flag``, else b (arrays with the agents on their first axis, or a
    traced agent's own values under vmap). ``flag`` from ``Problem.agents_in``: True or False
    gives a or b itself (a callable is called only where it is chosen, so a branch that no
    agent takes is never traced); a mask selects with ``jnp.where`` over the trailing axes."""
    if flag is True or flag is False:
        out = a if flag else b
        return out() if callable(out) else out
    a, b = (v() if callable(v) else v for v in (a, b))
    f = jnp.asarray(flag)
    return jnp.where(f.reshape(f.shape + (1,) * (jnp.ndim(a) - f.ndim)), a, b)


def flag_axis(flag):
    """``in_axes`` of a flag of ``Problem.agents_in`` in a vmap over agents: None where it is
    static (True, False), 0 where it is a mask."""
    return None if flag is True or flag is False else 0


def flag_array(flag, n, dtype):
    """A flag of ``Problem.agents_in`` as an (n,) array of ``dtype`` (True, False broadcast)."""
    return jnp.broadcast_to(jnp.asarray(flag), (n,)).astype(dtype)


def node_times(prob, dtype):
    """t_k = k h of the nodes k = 0 … N (N + 1,), or None where nothing depends on time
    (the programs of problems without moving obstacles or V(X, t) do not carry them)."""
    if not prob.time_dependent:
        return None
    return (jnp.arange(prob.steps + 1) / prob.steps).astype(dtype) * prob.horizon


def interior_times(prob, dtype):
    """``node_times`` of the interior nodes 1 … N − 1 (N − 1,), or None."""
    times = node_times(prob, dtype)
    return None if times is None else times[1 : prob.steps]


def problem_of(prob_b, b, batched=True):
    """Problem ``b`` of a stack of problems (``_pytree.stack``), traceable; ``batched`` False:
    ``prob_b`` is one problem, not stacked, and is returned."""
    return jax.tree.map(lambda leaf: leaf[b], prob_b) if batched else prob_b


def per_problem(fn, prob_b, path_b, batched=True):
    """``fn(prob, path)`` of every problem of a stack and its path of ``path_b`` (vmapped),
    or, ``batched`` False, of the one problem ``prob_b`` (not stacked) at ``path_b[0]``, the
    results given the leading axis a stack's would have: a batch's programs and a single
    problem's share one body (a vmapped program of one is slower at LLVM level 0)."""
    if batched:
        return jax.vmap(fn)(prob_b, path_b)
    return jax.tree.map(lambda a: a[None], fn(prob_b, path_b[0]))


def _unit_times(prob):
    return np.linspace(0.0, 1.0, prob.steps + 1).astype(prob.horizon.dtype)


def batch_times(probs):
    """``times`` of concrete problems of one structure, stacked (batch, steps + 1): the same
    arithmetic on the host, one transfer."""
    horizons = np.stack([np.asarray(p.horizon) for p in probs])
    return jax.device_put(_unit_times(probs[0])[None] * horizons[:, None])


def check_path(prob, path, name="path", batch=()):
    """``path`` as an array, or a ValueError naming ``name`` where its shape is not
    (*batch, n_agents, steps + 1, *point_shape). On a product a path may be the tuple of
    its factors' paths (``sol.path``), packed here."""
    if isinstance(prob.manifold, FlatProduct) and isinstance(path, (tuple, list)):
        try:
            path = prob.manifold.product.pack(path)
        except ValueError as e:
            raise ValueError(f"{name}: {e}") from None
    path = jnp.asarray(path)
    expected = (*batch, *prob.path_shape)
    if path.shape != expected:
        raise ValueError(f"{name}: expected shape {expected}, got {path.shape}")
    return path


__all__ = ["Agent", "Problem", "check_path", "flag_axis", "interior_times", "node_times", "pick"]
