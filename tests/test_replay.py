"""The device ring buffer: layout from a dummy transition, wrap-around, sampling only written slots."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tasrl_jax.replay import replay_add, replay_init, replay_sample

DUMMY = {"obs": jnp.zeros((2,), jnp.float32), "done": jnp.zeros((), bool), "id": jnp.zeros((), jnp.int32)}


def batch(ids):
    ids = jnp.asarray(ids, jnp.int32)
    return {"obs": jnp.stack([ids, -ids], -1).astype(jnp.float32), "done": ids % 2 == 0, "id": ids}


def test_init_shapes_dtypes_from_the_dummy_transition():
    buffer = replay_init(DUMMY, 7)
    assert buffer.capacity == 7
    assert buffer.data["obs"].shape == (7, 2) and buffer.data["obs"].dtype == jnp.float32
    assert buffer.data["done"].dtype == jnp.bool_ and buffer.data["id"].dtype == jnp.int32
    assert int(buffer.size) == 0 and int(buffer.position) == 0


def test_writes_wrap_around_overwriting_the_oldest():
    buffer = replay_init(DUMMY, 5)
    buffer = replay_add(buffer, batch([1, 2, 3]))
    assert int(buffer.size) == 3 and int(buffer.position) == 3
    buffer = replay_add(buffer, batch([4, 5, 6, 7]))
    # Slots 3, 4 take 4, 5; then 6, 7 wrap to slots 0, 1; slot 2 still holds 3.
    np.testing.assert_array_equal(buffer.data["id"], [6, 7, 3, 4, 5])
    np.testing.assert_array_equal(buffer.data["obs"][:, 1], [-6, -7, -3, -4, -5])
    np.testing.assert_array_equal(buffer.data["done"], [True, False, False, True, False])
    assert int(buffer.size) == 5 and int(buffer.position) == 2


def test_add_is_jittable_and_vmappable_over_seeds():
    buffers = jax.vmap(lambda _: replay_init(DUMMY, 4))(jnp.arange(3))
    batches = jax.vmap(batch)(jnp.arange(6).reshape(3, 2))
    buffers = jax.jit(jax.vmap(replay_add))(buffers, batches)
    np.testing.assert_array_equal(buffers.data["id"][:, :2], [[0, 1], [2, 3], [4, 5]])
    np.testing.assert_array_equal(buffers.size, [2, 2, 2])


def test_sampling_draws_only_written_slots_and_all_of_them():
    buffer = replay_add(replay_init(DUMMY, 100), batch(np.arange(1, 11)))  # 10 of 100 slots written
    sample = jax.jit(replay_sample, static_argnums=2)(buffer, jax.random.PRNGKey(0), 5000)
    ids = np.asarray(sample["id"])
    assert set(ids.tolist()) == set(range(1, 11))  # never an empty slot (id 0)
    counts = np.bincount(ids, minlength=11)[1:]
    assert counts.min() > 350 and counts.max() < 650  # uniform: 500 expected each
    np.testing.assert_array_equal(np.asarray(sample["obs"])[:, 0], ids)  # leaves stay aligned


def test_sampling_after_wrap_covers_the_whole_buffer():
    buffer = replay_init(DUMMY, 8)
    for start in range(0, 20, 4):
        buffer = replay_add(buffer, batch(np.arange(start, start + 4) + 1))
    ids = set(np.asarray(replay_sample(buffer, jax.random.PRNGKey(1), 2000)["id"]).tolist())
    assert ids == set(range(13, 21))  # the newest 8 of 20


def test_rejects_oversized_and_ragged_batches():
    buffer = replay_init(DUMMY, 3)
    with pytest.raises(ValueError, match="capacity 3"):
        replay_add(buffer, batch([1, 2, 3, 4]))
    with pytest.raises(ValueError, match="same leading size"):
        replay_add(buffer, {"obs": jnp.zeros((2, 2)), "done": jnp.zeros((3,), bool), "id": jnp.zeros((2,), jnp.int32)})
    with pytest.raises(ValueError, match="capacity must be"):
        replay_init(DUMMY, 0)
