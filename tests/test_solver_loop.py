"""The fixed-trip Newton loop (envs/solver_loop.py) and the physics modes that select it.

The fixed loop must give the same physics as MJX's while loop and leave no `while` in the
traced step; `bounded_while` must equal `lax.while_loop` on loops of known trip counts.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import solver_loop
from envs.base import Physics, parse_physics


def _primitives(jaxpr, out=None) -> list[str]:
    """Every primitive name in a jaxpr, sub-jaxprs (scan, cond, while, pjit) included."""
    out = [] if out is None else out
    for eqn in jaxpr.eqns:
        out.append(eqn.primitive.name)
        for value in eqn.params.values():
            for sub in value if isinstance(value, (list, tuple)) else [value]:
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    _primitives(inner, out)
    return out


# --- bounded_while ------------------------------------------------------------------------


def _halving_loop():
    """(cond, body) of a loop whose trip count depends on the data: halve x while x > 1."""
    return (lambda v: v[0] > 1.0), (lambda v: (v[0] / 2.0, v[1] + 1))


def test_bounded_while_equals_while_loop_per_element_under_vmap():
    xs = jnp.array([0.5, 3.0, 10.0, 100.0])  # 0, 2, 4, 7 halvings
    cond, body = _halving_loop()
    ref = jax.vmap(lambda x: jax.lax.while_loop(cond, body, (x, 0)))(xs)
    got = jax.jit(jax.vmap(lambda x: solver_loop.bounded_while(cond, body, (x, 0), 7)))(xs)
    np.testing.assert_array_equal(np.asarray(got[1]), [0, 2, 4, 7])
    np.testing.assert_array_equal(np.asarray(got[1]), np.asarray(ref[1]))
    # independent numpy reference of the values
    expect = [x / 2.0**n for x, n in zip([0.5, 3.0, 10.0, 100.0], [0, 2, 4, 7], strict=True)]
    np.testing.assert_allclose(np.asarray(got[0]), expect)
    jaxpr = jax.make_jaxpr(lambda x: solver_loop.bounded_while(cond, body, (x, 0), 7))(1.0)
    assert "while" not in _primitives(jaxpr.jaxpr)


def test_bounded_while_stops_at_its_cap_and_rejects_zero():
    cond, body = _halving_loop()
    v, n = solver_loop.bounded_while(cond, body, (jnp.float32(100.0), 0), 3)
    assert int(n) == 3 and float(v) == pytest.approx(12.5)  # the cap, not convergence
    with pytest.raises(ValueError, match="max_iter >= 1"):
        solver_loop.bounded_while(cond, body, (1.0, 0), 0)
    with pytest.raises(ValueError, match="max_iter >= 1"), solver_loop.fixed_newton_loop(0):
        pass


def test_context_is_restored_and_other_loops_are_untouched():
    cond, body = _halving_loop()
    with solver_loop.fixed_newton_loop(4):
        with solver_loop.fixed_newton_loop(2):
            assert solver_loop._state.max_iter == 2
        assert solver_loop._state.max_iter == 4
        # a loop whose carry is not the solver's Context keeps its while loop
        lax = solver_loop._Jax().lax
        jaxpr = jax.make_jaxpr(lambda x: lax.while_loop(cond, body, (x, 0)))(5.0)
        assert "while" in _primitives(jaxpr.jaxpr)
    assert solver_loop._state.max_iter is None


# --- physics modes ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "mode, parsed",
    [
        ("faithful", Physics(None, None, "while")),
        ("faithful fixed", Physics(None, None, "fixed")),
        ("fast", Physics(4, 8, "while")),
        ("fast while", Physics(4, 8, "while")),
        ("solver 4:1", Physics(4, 1, "while")),
        ("solver 4:1 fixed", Physics(4, 1, "fixed")),
    ],
)
def test_parse_physics(mode, parsed):
    assert parse_physics(mode) == parsed
    assert envs.solver_caps(mode) == (None if parsed.newton is None else parsed[:2])


@pytest.mark.parametrize("bad", ["fast fast", "while", "fast loop", "solver 4:1 while fixed"])
def test_parse_physics_rejects_bad_loops(bad):
    with pytest.raises(ValueError, match=r"unknown physics .*Newton loop \(while, fixed\)"):
        parse_physics(bad)


def test_set_solver_names_its_loop():
    env = envs.make("ohob_cube")
    assert env.newton_loop == "while"  # faithful
    assert env.set_solver(4, 1).physics == "solver 4:1"
    assert env.set_solver(4, 1, loop="fixed").physics == "solver 4:1 fixed"
    assert env.newton_loop == "fixed"
    assert envs.make("hopper", physics="fast").newton_loop == "while"
    with pytest.raises(ValueError, match="unknown Newton loop"):
        env.set_solver(4, 1, loop="for")


# --- the physics itself -------------------------------------------------------------------


@pytest.fixture(scope="module")
def cube_steps():
    """10 env steps of 6 cube envs under random actions, per Newton loop (same keys), from one
    reset: the loops share the state's structure, and a second reset compile costs ~15 s."""
    out = {}
    start = envs.make("ohob_cube", physics="fast")
    state = jax.jit(jax.vmap(start.reset))(jax.random.split(jax.random.PRNGKey(3), 6))
    for loop in ("while", "fixed"):
        env = envs.make("ohob_cube", physics=f"fast {loop}")

        def run(state, key, env=env):
            def body(s, k):
                a = jax.random.uniform(k, (6, env.action_size), minval=-1.0, maxval=1.0)
                s = jax.vmap(env.step)(s, a)
                return s, s.obs

            return jax.lax.scan(body, state, jax.random.split(key, 10))[1]

        jaxpr = jax.make_jaxpr(run)(state, jax.random.PRNGKey(4))
        obs = np.asarray(jax.jit(run)(state, jax.random.PRNGKey(4)))
        out[loop] = (_primitives(jaxpr.jaxpr), obs)
    return out


def test_fixed_loop_leaves_no_while_in_the_step(cube_steps):
    assert "while" in cube_steps["while"][0]
    assert "while" not in cube_steps["fixed"][0]


def test_fixed_loop_gives_the_while_loops_physics(cube_steps):
    obs_while, obs_fixed = cube_steps["while"][1], cube_steps["fixed"][1]
    assert np.isfinite(obs_fixed).all()
    # the ball moved (the contact solve was exercised), and both loops agree to float rounding
    assert np.abs(obs_while[-1] - obs_while[0]).max() > 1e-3
    np.testing.assert_allclose(obs_fixed, obs_while, atol=1e-6)
