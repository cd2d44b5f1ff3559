"""The README's library example runs as written, and says what it claims."""

import contextlib
import io
import pathlib
import re

README = pathlib.Path(__file__).resolve().parent.parent / "README.md"


def _library_example(heading="## A library example") -> str:
    text = README.read_text()
    section = text[text.index(heading) :]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_library_example_runs_and_its_solutions_are_certified(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    scope = {}
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(_library_example(), "README.md", "exec"), scope)
    sol, rep, sols = scope["sol"], scope["rep"], scope["sols"]
    assert sol.converged and rep.clearance.feasible and rep.clearance.proven
    assert rep.el_max < 0.05  # the README's caption: 1.8e-2 at N = 64
    assert all(sols.converged) and len(sols) == 3
    assert (tmp_path / "paths.png").stat().st_size > 10_000
    assert out.getvalue().split()[0] == "converged"


def test_the_moving_obstacle_example_says_what_it_prints():
    import jax

    import rvplan as rv

    scope = {"rv": rv, "jax": jax}
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(_library_example("## Obstacles that move"), "README.md", "exec"), scope)
    assert scope["sol"].converged and scope["standing"].converged
    assert out.getvalue().splitlines() == ["proven clear", "crossing"]
