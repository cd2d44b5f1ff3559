"""Exact solutions of the continuous problem (DESIGN.md §4, and two derived here)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import rvplan as rv


def fit_linear_ode(roots, T, y0, dy0, yT, dyT):
    """Coefficients c of y = Re Σ c_j e^{r_j t} (distinct roots r_j) matching Hermite data."""
    roots = np.asarray(roots, dtype=complex)
    A = np.array([np.ones(4), roots, np.exp(roots * T), roots * np.exp(roots * T)])
    c = np.linalg.solve(A, np.array([y0, dy0, yT, dyT], dtype=complex))

    def y(t, d=0):
        t = np.asarray(t, dtype=float)[..., None]
        return np.real(np.sum(c * roots**d * np.exp(roots * t), axis=-1))

    return y


def profile(kappa, T, a, L, b):
    """θ(t) with θ⁗ − κθ̈ = 0, θ(0) = 0, θ'(0) = a, θ(T) = L, θ'(T) = b."""
    if kappa == 0:
        # cubic Hermite; written with the basis 1, t, t², t³
        A = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [1, T, T**2, T**3], [0, 1, 2 * T, 3 * T**2]], float)
        c = np.linalg.solve(A, [0.0, a, L, b])
        return lambda t, d=0: np.polyval(np.polyder(c[::-1], d) if d else c[::-1], t)
    k = np.sqrt(kappa)
    A = np.array(
        [
            [1, 0, 1, 0],
            [0, 1, 0, k],
            [1, T, np.cosh(k * T), np.sinh(k * T)],
            [0, 1, k * np.sinh(k * T), k * np.cosh(k * T)],
        ]
    )
    c = np.linalg.solve(A, [0.0, a, L, b])

    def th(t, d=0):
        t = np.asarray(t, float)
        base = [(c[0] + c[1] * t) if d == 0 else (c[1] if d == 1 else 0.0) * np.ones_like(t)]
        ch, sh = np.cosh(k * t), np.sinh(k * t)
        hyper = c[2] * k**d * (ch if d % 2 == 0 else sh) + c[3] * k**d * (sh if d % 2 == 0 else ch)
        return base[0] + hyper

    return th


def geodesic_problem(M, kappa, N, T=1.0, a=0.4, L=1.3, b=0.2, seed=0):
    """Case 2 along the geodesic γ(s) = exp(x0, s u): the exact solution is γ(θ(t))."""
    x0 = M.random_point(jax.random.PRNGKey(seed))
    u = M.random_tangent(jax.random.PRNGKey(seed + 1), x0)
    u = u / M.norm(x0, u)
    th = profile(kappa, T, a, L, b)

    def gamma(s):
        return M.exp(x0, s * u)

    def gamma_dot(s):
        return jax.jvp(gamma, (jnp.asarray(s, float),), (jnp.asarray(1.0),))[1]

    agent = rv.Agent(start=x0, start_velocity=a * u, end=gamma(L), end_velocity=b * gamma_dot(L))
    prob = rv.Problem(M, [agent], horizon=T, steps=N, kappa=kappa)

    def exact(t):
        return jax.vmap(gamma)(jnp.asarray(th(np.asarray(t))))

    return prob, exact


def latitude_point(phi, angle):
    return jnp.array([np.sin(phi) * np.cos(angle), np.sin(phi) * np.sin(angle), np.cos(phi)])


def latitude_velocity(phi, angle, omega):
    return omega * np.sin(phi) * jnp.array([-np.sin(angle), np.cos(angle), 0.0])


def height_potential(c):
    """V(X) = c Σ_i z_i: the potential that holds a uniform latitude circle in place."""
    return lambda X: c * jnp.sum(X[:, 2])


def latitude_problem(N, phi=np.pi / 4, omega=1.5, T=1.0, kappa=0.0, with_potential=False):
    """Uniform motion on the circle of colatitude φ.

    The EL residual of the circle x(t) = (sin φ cos ωt, sin φ sin ωt, cos φ) with V = c z is
    [ω² sin φ cos φ (ω² cos 2φ + κ) − c sin φ] e_θ (extrinsic formula of DESIGN.md §4), so
    it is an exact solution for c = ω² cos φ (ω² cos 2φ + κ): c = 0 at φ = π/4, κ = 0 (no
    potential needed; this is the Riemannian cubic that tests the curvature term).
    """
    c = omega**2 * np.cos(phi) * (omega**2 * np.cos(2 * phi) + kappa)
    agent = rv.Agent(
        start=latitude_point(phi, 0.0),
        start_velocity=latitude_velocity(phi, 0.0, omega),
        end=latitude_point(phi, omega * T),
        end_velocity=latitude_velocity(phi, omega * T, omega),
    )
    potential = height_potential(c) if with_potential else None
    prob = rv.Problem(rv.Sphere(2), [agent], horizon=T, steps=N, kappa=kappa, potential=potential)

    def exact(t):
        return jnp.stack([latitude_point(phi, omega * tk) for tk in np.asarray(t)])

    return prob, exact


def harmonic_problem(N, stiffness=(3.0, 5.0, 2.0), kappa=0.7, T=1.5, mass=2.0, inertia=0.5):
    """SE(2) with V = ½ Σ k_i q_i²: each coordinate solves q⁗ − κq̈ + (k_i / g_i) q = 0.

    The metric weights g = (m, m, J) enter through the Riemannian gradient G⁻¹∇V (the
    paper's gradients forget them, erratum 3). Roots of r⁴ − κr² + ω² = 0 give the closed form.
    """
    M = rv.SE2(mass=mass, inertia=inertia)
    k = jnp.asarray(stiffness)
    g = np.array([mass, mass, inertia])
    x0, v0 = np.array([1.0, -0.5, 0.3]), np.array([0.2, 0.8, -1.0])
    xT, vT = np.array([-0.4, 0.9, 2.0]), np.array([0.5, 0.0, 0.4])
    sols = []
    for i in range(3):
        w2 = float(k[i]) / g[i]
        r2 = np.roots([1.0, -kappa, w2])  # r² values
        roots = np.concatenate([np.sqrt(r2.astype(complex)), -np.sqrt(r2.astype(complex))])
        sols.append(fit_linear_ode(roots, T, x0[i], v0[i], xT[i], vT[i]))
    agent = rv.Agent(start=x0, start_velocity=v0, end=xT, end_velocity=vT)
    prob = rv.Problem(M, [agent], horizon=T, steps=N, kappa=kappa, potential=lambda X: 0.5 * jnp.sum(k * X[:, :] ** 2))

    def exact(t):
        return jnp.stack([jnp.asarray(s(np.asarray(t))) for s in sols], axis=-1)

    return prob, exact


def circling_problem(N, mass=2.0, inertia=0.5, kappa=0.5, sigma=0.5, omega=1.0, T=2.0, turn=(0.3, -0.7)):
    """Two SE(2) bodies circling their midpoint, V = σ/‖p₁ − p₂‖² (issue 21's case): p₁ = −p₂ =
    R(cos ωt, sin ωt), headings 0.2 + turn_i t. Each p solves p⁗ − κp̈ + ∇V/m = 0 with
    ∇_{p₁}V = −σ p₁/(4R⁴), so ω⁴ + κω² = σ/(4 m R⁴) fixes R; a linear heading is free.
    Returns (problem, exact) with exact(t) of shape (2, len(t), 3)."""
    R = (sigma / (4.0 * mass * (omega**4 + kappa * omega**2))) ** 0.25

    def exact(t):
        t = np.asarray(t, dtype=float)
        out = []
        for i, s in enumerate((1.0, -1.0)):
            p = s * R * np.stack([np.cos(omega * t), np.sin(omega * t)], -1)
            out.append(np.concatenate([p, (0.2 + turn[i] * t)[..., None]], -1))
        return np.stack(out)

    def velocity(t, i):
        s = 1.0 if i == 0 else -1.0
        return np.array([-s * R * omega * np.sin(omega * t), s * R * omega * np.cos(omega * t), turn[i]])

    x0, xT = exact(np.array([0.0]))[:, 0], exact(np.array([T]))[:, 0]
    agents = [rv.Agent(x0[i], velocity(0.0, i), end=xT[i], end_velocity=velocity(T, i)) for i in range(2)]
    prob = rv.Problem(rv.SE2(mass=mass, inertia=inertia), agents, horizon=T, steps=N, kappa=kappa,
                      collision=rv.Collision(sigma=sigma))  # fmt: skip
    return prob, exact


def fitted_order(steps, errors):
    """Slope of log(error) against log(h), fitted to three N or more (two points always fit
    a line, so they could not show that the errors follow one)."""
    if len(steps) < 3:
        raise ValueError(f"fitted_order: need at least three N, got {list(steps)}")
    return float(np.polyfit(np.log(1.0 / np.asarray(steps, float)), np.log(np.asarray(errors)), 1)[0])
