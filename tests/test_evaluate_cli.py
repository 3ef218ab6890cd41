"""The `mbpo-eval` command: a run's policies read from a checkpoint give the episodes that the
whole restored state gives, an HTML replay of one of them, and clear errors on bad input."""

import json
import os
import re

import jax
import numpy as np
import pytest

from mbpo_jax import checkpoint
from mbpo_jax.config import override, preset
from mbpo_jax.mbpo import MBPO
from scripts.evaluate import main, summarize
from scripts.train import read_run, write_run_config

SEEDS = [2, 7]


def _save_run(out, cfg, epochs):
    """A run directory as mbpo-train leaves it, with a checkpoint at each of `epochs` whose
    policies differ by seed and by epoch (a fresh init's would barely act)."""
    algo = MBPO(cfg)
    state = algo.init(SEEDS)
    write_run_config(str(out), cfg, SEEDS)
    states = {}
    for epoch in epochs:
        params = state.seeds.sac.policy_params
        leaves, treedef = jax.tree.flatten(params)
        keys = jax.random.split(jax.random.PRNGKey(epoch), len(leaves))
        noisy = [x + 0.5 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys, strict=True)]
        sac = state.seeds.sac.replace(policy_params=jax.tree.unflatten(treedef, noisy))
        states[epoch] = state.replace(seeds=state.seeds.replace(sac=sac))
        checkpoint.save(os.path.join(out, "checkpoints"), epoch, states[epoch])
    return states


@pytest.fixture(scope="module")
def point_mass_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    return str(out), _save_run(out, preset("point_mass").validate(), (1, 3))


def test_episodes_are_the_whole_states_evaluation(point_mass_run, tmp_path, capsys):
    run, states = point_mass_run
    out = tmp_path / "eval.json"
    assert main([run, "--episodes", "6", "--eval-seed", "4", "--out", str(out)]) == 0
    got = json.loads(out.read_text())
    assert (got["checkpoint_epoch"], got["env_steps"], got["episodes"]) == (3, 300, 6)
    # the independent path: the whole state restored, evaluated as mbpo-train does
    cfg = override(preset("point_mass"), ["eval_episodes=6"]).validate()
    want = jax.device_get(MBPO(cfg).evaluate(states[3], jax.random.PRNGKey(4)))
    assert [s["seed"] for s in got["per_seed"]] == SEEDS
    for i, s in enumerate(got["per_seed"]):
        np.testing.assert_allclose(s["returns"], want.returns[i], rtol=1e-6)
        assert s["lengths"] == [20] * 6  # the point mass runs to its time limit
    seed_means = np.asarray(want.returns).mean(axis=1)
    assert got["return_mean"] == pytest.approx(seed_means.mean(), rel=1e-6)
    assert got["return_std"] == pytest.approx(seed_means.std(), rel=1e-5)
    assert seed_means[0] != pytest.approx(seed_means[1])  # the seeds' policies do differ
    assert f"return {got['return_mean']:.1f} +- {got['return_std']:.1f}" in capsys.readouterr().out

    # an older checkpoint by number, and another key: other episodes
    older = tmp_path / "eval_1.json"
    assert main([run, "--episodes", "6", "--step", "1", "--out", str(older)]) == 0
    got1 = json.loads(older.read_text())
    want1 = jax.device_get(MBPO(cfg).evaluate(states[1], jax.random.PRNGKey(0)))
    assert got1["checkpoint_epoch"] == 1
    np.testing.assert_allclose(got1["per_seed"][1]["returns"], want1.returns[1], rtol=1e-6)


def test_summarize_takes_the_seeds_spread_of_their_mean_returns():
    returns = np.array([[1.0, 3.0], [10.0, 14.0], [4.0, 4.0]])
    got = summarize(returns, np.ones((3, 2), int), [0, 1, 2])
    assert got["return_mean"] == pytest.approx(6.0)  # means 2, 12, 4
    assert got["return_std"] == pytest.approx(np.std([2.0, 12.0, 4.0]))
    assert [s["return_std"] for s in got["per_seed"]] == [1.0, 2.0, 0.0]


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--episodes", "0"], "--episodes must be positive"),
        (["--step", "9"], r"no checkpoint 9 in .* holds \[1, 3\]"),
        (["--html", "x.html"], "point_mass has no MuJoCo model to draw"),
        (["--html-seed", "2"], "--html-seed needs --html"),
        (["--out", "/nonexistent/dir/e.json"], "directory /nonexistent/dir does not exist"),
    ],
)
def test_bad_input_is_one_clear_line(point_mass_run, capsys, extra, message):
    assert main([point_mass_run[0], *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("mbpo-eval: error: ") and len(err.splitlines()) == 1
    assert re.search(message, err), err


def test_missing_run_and_an_existing_output_are_refused_and_nothing_is_lost(
    point_mass_run, tmp_path, capsys
):
    assert main([str(tmp_path / "nope")]) == 2
    assert "config.json not found" in capsys.readouterr().err
    out = tmp_path / "kept.json"
    out.write_text("mine")
    assert main([point_mass_run[0], "--episodes", "2", "--out", str(out)]) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err
    assert out.read_text() == "mine"
    assert main([point_mass_run[0], "--episodes", "2", "--out", str(out), "--overwrite"]) == 0
    assert json.loads(out.read_text())["episodes"] == 2


def test_html_replays_the_evaluations_first_episode_of_the_seed(tmp_path, capsys):
    from tests.test_render import _embedded

    cfg = override(preset("hopper-cpu-quick"), ["episode_length=12"]).validate()
    run = tmp_path / "hopper"
    _save_run(run, cfg, (2,))
    page, out = tmp_path / "seed7.html", tmp_path / "eval.json"
    argv = [str(run), "--episodes", "3", "--html", str(page), "--html-seed", "7"]
    assert main([*argv, "--out", str(out)]) == 0
    got = json.loads(out.read_text())
    html = got["html"]
    assert html["seed"] == 7 and html["path"] == str(page)
    # the recorded episode is seed 7's first test episode: the same return and length
    assert html["return"] == pytest.approx(got["per_seed"][1]["returns"][0], rel=1e-5, abs=1e-5)
    assert html["length"] == got["per_seed"][1]["lengths"][0]
    frames = _embedded(page.read_text())["states"]["x"]
    assert len(frames) == html["length"] + 1  # the initial pose, then one per step
    assert "seed 7's first episode" in capsys.readouterr().out


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """Two epochs of the point mass, so D_env holds ten 20-step episodes and the model is fit."""
    from scripts.train import main as train

    out = str(tmp_path_factory.mktemp("trained"))
    argv = ["--preset", "point_mass", "--no-progress", "--set", "eval_episodes=4"]
    assert train([*argv, "--total-steps", "200", "--out", out]) == 0
    return out


def test_model_error_on_every_segment_of_d_env_against_a_hand_count(trained_run, tmp_path):
    out = tmp_path / "model.json"
    argv = [trained_run, "--episodes", "2", "--model-horizon", "3", "--out", str(out)]
    assert main(argv) == 0
    got = json.loads(out.read_text())["model_error"]
    # ten episodes of 20 steps hold 18 segments of 3 steps each; fewer than 1000, all are used
    assert (got["horizon"], got["mode"], got["segments_per_seed"]) == (3, "mean", 180)
    # the no-change floor by hand, from the whole restored state's D_env
    cfg, seeds = read_run(trained_run)
    template = jax.eval_shape(lambda: MBPO(cfg).init(seeds))
    _, state = checkpoint.restore(os.path.join(trained_run, "checkpoints"), template)
    obs = np.asarray(state.seeds.env_buffer.data.obs[0, :200]).reshape(10, 20, -1)
    nxt = np.asarray(state.seeds.env_buffer.data.next_obs[0, :200]).reshape(10, 20, -1)
    var = np.var(obs.reshape(200, -1), axis=0)
    want = [
        np.mean(
            [np.mean((nxt[e, t + h] - obs[e, t]) ** 2 / var) for e in range(10) for t in range(18)]
        )
        for h in range(3)
    ]
    np.testing.assert_allclose(got["no_change_mean"], want, rtol=1e-5)
    (seed,) = got["per_seed"]
    assert seed["no_change"] == got["no_change_mean"] and len(seed["reward_abs"]) == 3
    # a fit model of the point mass beats holding still, and its error grows with h
    assert np.all(np.asarray(seed["model"]) < np.asarray(seed["no_change"]))
    assert seed["model"][0] < seed["model"][1] < seed["model"][2]


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--model-horizon", "21"], "holds no 21 consecutive steps"),
        (["--model-horizon", "3", "--model-rows", "2"], "in its newest 2 rows"),
        (["--model-horizon", "3", "--model-mode", "member"], "--model-mode 'member' unknown"),
        (["--model-horizon", "-1"], "--model-horizon must be >= 0"),
    ],
)
def test_model_error_bad_input_is_one_clear_line(trained_run, capsys, extra, message):
    assert main([trained_run, "--episodes", "2", *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("mbpo-eval: error: ") and message in err, err


def test_model_error_follows_each_environment_of_a_vectorised_run(tmp_path):
    """With 2 environments a step's transitions interleave in D_env: every 20-step episode of
    either still gives its 18 segments of 3 steps (a wrong stride would join none)."""
    from scripts.train import main as train

    out = str(tmp_path / "two_envs")
    argv = ["--preset", "point_mass", "--no-progress", "--set", "eval_episodes=2"]
    assert train([*argv, "--set", "num_envs=2", "--total-steps", "200", "--out", out]) == 0
    result = tmp_path / "eval.json"
    assert main([out, "--episodes", "2", "--model-horizon", "3", "--out", str(result)]) == 0
    got = json.loads(result.read_text())["model_error"]
    assert got["segments_per_seed"] == 10 * 18
    assert np.all(np.asarray(got["model_mean"]) < np.asarray(got["no_change_mean"]))
