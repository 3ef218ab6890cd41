import gc

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbpo_jax import checkpoint


def _state(seed=0):
    k = jax.random.PRNGKey(seed)
    return {
        "w": jax.random.normal(k, (3, 4)),
        "step": jnp.int32(7 + seed),
        "empty": jnp.zeros((2, 0, 5)),  # MJX data has zero-size leaves
        "nested": (jnp.arange(5), {"key": k}),
    }


def test_round_trip_with_empty_leaves(tmp_path):
    checkpoint.save(str(tmp_path), 3, _state(0))
    checkpoint.save(str(tmp_path), 5, _state(1))
    assert checkpoint.latest_step(str(tmp_path)) == 5
    step, got = checkpoint.restore(str(tmp_path), _state(9))
    assert step == 5
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(_state(1)), strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    step, got = checkpoint.restore(str(tmp_path), _state(9), step=3)
    assert step == 3 and int(got["step"]) == 7
    # an abstract target (what `mbpo-train --resume` passes) restores the same arrays
    step, got = checkpoint.restore(str(tmp_path), jax.eval_shape(_state, 9))
    assert step == 5
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(_state(1)), strict=True):
        assert isinstance(a, jax.Array) and a.shape == b.shape and a.dtype == b.dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# Orbax reads a checkpoint's arrays as concurrent coroutines; when the damaged files make one
# fail, it abandons the others mid-read, and Python reports each as an unraisable exception
# when it is collected (or as an "Event loop is closed" one from orbax's threads). Collecting
# them at the end of the test reports most of them here, where this filter applies. A few
# finish later and are reported under whichever test comes next, as unraisable exceptions or
# "never awaited" RuntimeWarnings of orbax's read coroutine: pyproject.toml filters those by the
# coroutine's name. The CheckpointError itself is checked below.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_missing_mismatched_and_corrupt(tmp_path):
    with pytest.raises(checkpoint.CheckpointError, match="does not exist"):
        checkpoint.restore(str(tmp_path / "nope"), _state())
    (tmp_path / "empty").mkdir()
    with pytest.raises(checkpoint.CheckpointError, match="no complete checkpoint"):
        checkpoint.restore(str(tmp_path / "empty"), _state())
    checkpoint.save(str(tmp_path / "a"), 1, _state())
    bigger = {**_state(), "w": jnp.zeros((5, 4))}
    with pytest.raises(checkpoint.CheckpointError, match="does not match"):
        checkpoint.restore(str(tmp_path / "a"), bigger)
    # damage every stored file of the checkpoint
    for f in (tmp_path / "a" / "1").rglob("*"):
        if f.is_file():
            f.write_bytes(b"garbage")
    with pytest.raises(checkpoint.CheckpointError, match="corrupt"):
        checkpoint.restore(str(tmp_path / "a"), _state())
    gc.collect()


@pytest.mark.parametrize("reads_parts", [True, False])
def test_restore_part_reads_the_part_as_the_whole_restore_has_it(
    tmp_path, monkeypatch, reads_parts
):
    if not reads_parts:
        monkeypatch.setattr(checkpoint, "_reads_parts", lambda: False)
    checkpoint.save(str(tmp_path), 3, _state(0))
    checkpoint.save(str(tmp_path), 5, _state(1))
    template = jax.eval_shape(_state, 9)
    step, got = checkpoint.restore_part(str(tmp_path), template, lambda s: s["nested"])
    assert step == 5
    want = _state(1)["nested"]
    assert jax.tree.structure(got) == jax.tree.structure(want)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # a zero-size leaf is made, not read; an older step by number
    step, got = checkpoint.restore_part(
        str(tmp_path), template, lambda s: (s["empty"], s["step"]), step=3
    )
    assert step == 3 and got[0].shape == (2, 0, 5) and int(got[1]) == 7


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_restore_part_refuses_a_checkpoint_of_another_structure(tmp_path):
    def part(s):
        return s["step"]

    with pytest.raises(checkpoint.CheckpointError, match="does not exist"):
        checkpoint.restore_part(str(tmp_path / "nope"), _state(), part)
    checkpoint.save(str(tmp_path / "a"), 1, _state())
    # the part read is the same; another leaf of the whole is not: refused all the same
    bigger = {**_state(), "w": jnp.zeros((5, 4))}
    with pytest.raises(checkpoint.CheckpointError, match=r"array \d+ is float32\[3, 4\], expected"):
        checkpoint.restore_part(str(tmp_path / "a"), bigger, part)
    more = {**_state(), "extra": jnp.zeros(3)}
    with pytest.raises(checkpoint.CheckpointError, match="4 arrays stored, 5 expected"):
        checkpoint.restore_part(str(tmp_path / "a"), more, part)
    with pytest.raises(checkpoint.CheckpointError, match=r"no checkpoint 4 in .* holds \[1\]"):
        checkpoint.restore_part(str(tmp_path / "a"), _state(), part, step=4)
    with pytest.raises(checkpoint.CheckpointError, match=r"no checkpoint 4 in .* holds \[1\]"):
        checkpoint.restore(str(tmp_path / "a"), _state(), step=4)
    for f in (tmp_path / "a" / "1").rglob("*"):
        if f.is_file():
            f.write_bytes(b"garbage")
    with pytest.raises(checkpoint.CheckpointError, match="corrupt"):
        checkpoint.restore_part(str(tmp_path / "a"), _state(), part)
    gc.collect()
