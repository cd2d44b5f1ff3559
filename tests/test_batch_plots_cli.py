"""solve_batch (vmapped, sharded), figures, animation and the ``rvplan demo`` command."""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np
import pytest
from exact import geodesic_problem, latitude_problem

import rvplan as rv
from rvplan.cli import main
from rvplan.starts import feasible_start

matplotlib.use("Agg")


def test_solve_batch_matches_single_solves_on_every_device():
    probs = [latitude_problem(16, omega=w)[0] for w in (1.5, 1.0, 0.7)]  # padded to 4 devices
    sols = rv.solve_batch(probs)
    assert sols.devices == len(jax.devices()) == 4
    assert len(sols) == 3 and sols.path.shape == (3, 1, 17, 3)
    for i, p in enumerate(probs):
        one = rv.solve(p)
        assert sols.status[i] == one.status and bool(sols.converged[i])
        assert int(sols.iterations[i]) == one.iterations
        np.testing.assert_allclose(np.asarray(sols.path[i]), np.asarray(one.path), atol=1e-12)
        assert float(sols.energy[i]) == pytest.approx(float(one.energy), rel=1e-12)
        assert sols[i].problem is p
    again = rv.solve_batch([latitude_problem(16, omega=w)[0] for w in (0.5, 0.6, 0.8)])
    assert again.compile_time == 0.0 and all(again.converged)


def test_solve_batch_rejects_problems_of_different_structure():
    with pytest.raises(ValueError, match=r"probs\[1\]"):
        rv.solve_batch([latitude_problem(16)[0], latitude_problem(17)[0]])
    with pytest.raises(ValueError, match="probs"):
        rv.solve_batch([])
    with pytest.raises(ValueError, match="init"):
        rv.solve_batch([latitude_problem(16)[0]], init=np.zeros((2, 1, 17, 3)))
    # the starts are checked in one program; the error names the problem
    probs = [latitude_problem(16, omega=w)[0] for w in (1.5, 1.0, 0.7)]
    good = np.stack([np.asarray(feasible_start(p).path) for p in probs])
    for i, (change, message) in enumerate([(np.nan, "contains NaN"), (2.0, "not points of"), (None, "start")]):
        bad = good.copy()
        if change is None:
            bad[i, :, 0] = bad[i, :, 5]
        else:
            bad[i, 0, 7] *= change
        with pytest.raises(ValueError, match=rf"probs\[{i}\]: init: .*{message}"):
            rv.solve_batch(probs, init=bad)


def test_figures_render(tmp_path):
    prob, exact = latitude_problem(16)
    sol = rv.solve(prob)
    fig = rv.plot(sol)
    assert len(fig.axes) == 2  # front and back views
    fig.savefig(tmp_path / "sphere.png")
    # other spaces: speed and clearance against time
    gprob, gexact = geodesic_problem(rv.SO3(), 0.5, 16)
    fake = SimpleNamespace(
        problem=gprob, path=jnp.asarray(gexact(np.asarray(gprob.times)))[None], energy=0.0, status="exact"
    )
    fig = rv.plot(fake)
    fig.savefig(tmp_path / "so3.png")
    speed = fig.axes[0].lines[0].get_ydata()
    h = float(gprob.h)
    first = float(gprob.manifold.dist(gexact(np.array([0.0]))[0], gexact(np.array([h]))[0])) / h
    np.testing.assert_allclose(speed[0], first, rtol=1e-12)  # mean speed over the first segment
    anim = rv.animate(sol, save=tmp_path / "sphere.gif", frames=6)
    assert (tmp_path / "sphere.gif").stat().st_size > 1000
    assert anim is not None
    with pytest.raises(ValueError, match="animate"):
        rv.animate(fake)
    with pytest.raises(ValueError, match="plot"):
        rv.plot(42)


def test_demo_commands(tmp_path, capsys):
    assert main(["demo", "--steps", "32", "--out", str(tmp_path / "s"), "--verbose"]) == 0
    out = capsys.readouterr().out
    for text in ("converged", "EL residual", "certified clear", "compile (or load) time", "   0  "):
        assert text in out, text
    assert (tmp_path / "s" / "sphere.png").stat().st_size > 10_000
    assert (tmp_path / "s" / "sphere_diagnostics.png").stat().st_size > 10_000
    assert main(["demo", "se2", "--steps", "32", "--out", str(tmp_path / "p"), "--gif"]) == 0
    assert "tangential_jerk" in capsys.readouterr().out
    for name in ("se2.png", "se2_diagnostics.png", "se2.gif"):
        assert (tmp_path / "p" / name).stat().st_size > 10_000
    assert main(["demo", "--steps", "5", "--out", ""]) == 2
