"""The generic env pool: any observation dict (images too) in shared memory, per-slot actor resets.

A tiny pure-Python suite checks every action: an action predicted in an earlier episode of the
same slot (a stale queued chunk) makes the episode fail, so these tests fail if the pool does not
call ``actor.reset(slot)`` when a slot starts an episode.
"""

from __future__ import annotations

import multiprocessing as mp

import numpy as np
import pytest

from sambar_artifacts.errors import SambarError
from sambar_artifacts.policies import ChunkingActor, FeatureType, PolicyFeature
from sambar_artifacts.sim import Suite, evaluate

CHUNK = 4


def episode_id(seed: int, episode: int) -> int:
    return seed * 10 + episode


class ToyEnv:
    def __init__(self, render: bool):
        self.render = render

    def _obs(self):
        obs = {"observation.state": np.array([self.id, self.t], dtype=np.float64)}
        if self.render:
            obs["observation.images.cam"] = np.full((6, 5, 3), self.id, dtype=np.uint8)
        return obs

    def reset(self, seed, episode=0):
        self.id, self.t, self.bad = episode_id(seed, episode), 0, False
        self.length = 3 + episode % 4  # not a multiple of CHUNK: chunks are left over at episode ends
        return self._obs()

    def step(self, action):
        self.bad |= abs(float(action[0]) - self.id / 100) > 1e-6
        self.t += 1
        done = self.t >= self.length
        return self._obs(), done and not self.bad, done

    def episode_info(self):
        return {"goal": [float(self.id)]}

    def close(self):
        pass


class ToySuite(Suite):
    name = "toy-pool"

    def features(self, render=False):
        out = {"observation.state": PolicyFeature(FeatureType.STATE, (2,))}
        if render:
            out["observation.images.cam"] = PolicyFeature(FeatureType.VISUAL, (3, 6, 5))
        return {**out, "action": PolicyFeature(FeatureType.ACTION, (2,))}

    def resolve_tasks(self, spec):
        return ["count"]

    def instruction(self, task):
        return "count"

    def max_steps(self, task):
        return 10

    def make_env(self, task, *, render=False, stream="eval"):
        return ToyEnv(render)


class EchoChunks(ChunkingActor):
    """Predicts chunks that echo the episode id it saw; records resets and image checks."""

    def __init__(self, num_envs, forget_resets=False):
        super().__init__(num_envs, n_action_steps=CHUNK)
        self.resets: list[int | None] = []
        self.forget_resets = forget_resets
        self.images_ok = True

    def reset(self, env_index=None):
        self.resets.append(env_index)
        if not self.forget_resets:
            super().reset(env_index)

    def predict_chunk(self, observation, instructions):
        ids = observation["observation.state"][:, 0]
        if "observation.images.cam" in observation:
            self.images_ok &= bool((observation["observation.images.cam"] == ids[:, None, None, None]).all())
        return np.repeat(np.stack([ids / 100, np.zeros_like(ids)], axis=1)[:, None, :], CHUNK + 2, axis=1)


@pytest.mark.parametrize("workers, envs", [(1, 1), (2, 4)])
def test_chunking_actor_reset_exactly_when_a_slot_starts_an_episode(workers, envs):
    actors = []

    def make(n):
        actors.append(EchoChunks(n))
        return actors[-1]

    r = evaluate(ToySuite(), make, "count", seeds=[0, 1], episodes=5, workers=workers, envs_per_worker=envs)
    actor = actors[0]
    assert r["count"] == {0: [True] * 5, 1: [True] * 5}  # no action leaked across an episode end
    assert r.lengths["count"][1] == [3, 4, 5, 6, 3]
    assert r.goals["count"][1] == [[10.0], [11.0], [12.0], [13.0], [14.0]]
    slot_resets = [i for i in actor.resets if i is not None]
    assert actor.resets[0] is None and len(slot_resets) == 10  # one per episode, on its slot
    assert set(slot_resets) == set(range(actor.num_envs))
    assert mp.active_children() == []


def test_without_reset_stale_chunks_fail_episodes():
    actor = EchoChunks(1, forget_resets=True)
    r = evaluate(ToySuite(), actor, "count", seeds=[0], episodes=4, workers=1, envs_per_worker=1)
    assert r["count"][0][0] is True and not all(r["count"][0])  # the first episode is clean, later ones see stale actions


def test_image_observations_travel_through_shared_memory():
    actor = EchoChunks(2)
    r = evaluate(ToySuite(), actor, "count", seeds=[2], episodes=3, workers=1, envs_per_worker=2, render=True)
    assert r["count"][2] == [True] * 3 and actor.images_ok


def test_actor_given_as_instance_caps_the_slots_and_bad_output_is_refused():
    actor = EchoChunks(1)
    r = evaluate(ToySuite(), actor, "count", seeds=[0], episodes=2, workers=2, envs_per_worker=4)
    assert (r.workers, r.envs_per_worker) == (1, 1)

    class Wrong(EchoChunks):
        def predict_chunk(self, observation, instructions):
            return np.zeros((len(observation["observation.state"]), CHUNK, 3))

    with pytest.raises(SambarError, match=r"returned actions of shape \(1, 3\), expected \(1, 2\)"):
        evaluate(ToySuite(), Wrong(1), "count", seeds=[0], episodes=1, workers=1)
    assert mp.active_children() == []
