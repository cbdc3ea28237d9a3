"""TorchRL and gymnasium habits that used to break (issue 15, "TorchRL and gymnasium fit").

Before: a planner instance could not go to ``MultiSyncCollector`` / ``MultiAsyncCollector``
under spawn (``bad value(s) in fds_to_keep``: its ``torch.Generator`` attributes), one planner
used on two envs silently continued the other env's belief, ``gymnasium.make`` did not know
the ids until ``register_gymnasium_envs()``, ``GymEnv`` could not wrap Navigation
(``MultiBinary([8])``), ``VOPPPlanner(SerialEnv(...).model)`` failed on ``'list' object has
no attribute 'device'`` and the gym wrapper took no ``device``.
"""
from __future__ import annotations

import functools
import importlib
import io
import pickle

import gymnasium
import pytest
import torch
from torchrl.envs import GymEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

import torchrl_voila
from torchrl_voila._gymnasium import GYM_IDS
from torchrl_voila.envs import make
from torchrl_voila.envs.gym import POMDPGymEnv
from torchrl_voila.envs.problems import Tiger
from torchrl_voila.planners import GreedyPlanner, POMCPPlanner, RandomPlanner, VOPPPlanner


def _planners(model):
    return [
        RandomPlanner(model, num_particles=30, seed=1),
        POMCPPlanner(model, num_particles=30, num_simulations=20, seed=1),
        VOPPPlanner(model, num_iterations=2, num_simulations=40, num_particles=30, seed=1),
    ]


class _GeneratorSpy(pickle.Pickler):
    """Counts the torch.Generator objects a pickle would hold (each one a shared-memory
    tensor under spawn, whose file descriptor is gone by the time the worker starts)."""

    def __init__(self):
        super().__init__(io.BytesIO())
        self.generators = 0

    def reducer_override(self, obj):
        if isinstance(obj, torch.Generator):
            self.generators += 1
        return NotImplemented


# ---------------------------------------------------------------------- pickling
@pytest.mark.parametrize("index", range(3), ids=["random", "pomcp", "vopp"])
def test_planners_pickle_without_generators_and_restore_the_same_stream(index):
    env = make("tiger", seed=0)
    planner = _planners(env.model)[index]
    spy = _GeneratorSpy()
    spy.dump(planner)
    assert spy.generators == 0
    env.rollout(2, policy=planner)  # mid-episode: belief and generators are in use
    copy = pickle.loads(pickle.dumps(planner))
    assert copy.generator is not planner.generator
    assert torch.equal(copy.generator.get_state(), planner.generator.get_state())
    assert torch.equal(copy.model.generator.get_state(), planner.model.generator.get_state())
    assert (copy.belief == planner.belief).all()
    a = make("tiger", seed=5).rollout(4, policy=planner.reset() or planner)["action"]
    b = make("tiger", seed=5).rollout(4, policy=copy.reset() or copy)["action"]
    assert torch.equal(a, b)


def test_reuse_caches_are_left_out_of_the_pickle():
    planner = VOPPPlanner(Tiger(), num_iterations=1, num_simulations=10, num_particles=10)
    planner._reuse_tree = lambda: None  # a cache that cannot be pickled at all
    copy = pickle.loads(pickle.dumps(planner))
    assert copy._reuse_tree is None and planner._reuse_tree is not None


@pytest.mark.slow
@pytest.mark.parametrize("collector", ["MultiSyncCollector", "MultiAsyncCollector"])
def test_multiprocess_collectors_take_a_vopp_instance_under_spawn(collector):
    import multiprocessing

    import torchrl.collectors as collectors

    # TorchRL's default start method is spawn, unless the process set another one globally.
    assert multiprocessing.get_start_method(allow_none=True) in (None, "spawn")
    env_fn = functools.partial(make, "tiger", seed=0)
    policy = VOPPPlanner(env_fn().model, num_iterations=1, num_simulations=20, num_particles=50)
    c = getattr(collectors, collector)([env_fn] * 2, policy, frames_per_batch=8, total_frames=16)
    try:
        batches = [batch for batch in c]
    finally:
        c.shutdown()
    assert sum(batch.numel() for batch in batches) >= 16
    assert all(((batch["action"] >= 0) & (batch["action"] < 3)).all() for batch in batches)


# ---------------------------------------------------------------------- another env's belief
def test_a_planner_refuses_to_continue_another_envs_episode():
    env_a, env_b = make("tiger", seed=0), make("tiger", seed=1)
    policy = RandomPlanner(env_a.model, num_particles=20)
    td = env_a.reset()
    for _ in range(3):
        td = env_a.step_mdp(env_a.step(policy(td)))
    env_b.rollout(5, policy=policy)  # an evaluation rollout in between: starts fresh, fine
    with pytest.raises(RuntimeError, match="step_count 3 after the policy last saw step 4"):
        policy(td)  # back to env_a mid-episode: the belief is env_b's
    policy.reset()
    policy(td)  # after an explicit reset the caller owns the choice


def test_a_planner_refuses_a_batch_change_mid_episode():
    env = make("tiger", batch_size=[2], seed=0)
    other = make("tiger", batch_size=[3], seed=0)
    policy = RandomPlanner(env.model, num_particles=20)
    env.rollout(2, policy=policy)
    td = other.rollout(2, policy=RandomPlanner(other.model, num_particles=20))[..., -1]["next"]
    with pytest.raises(RuntimeError, match="a batch of 3 arrives mid-episode"):
        policy(td)


def test_the_same_step_twice_is_refused():
    env = make("tiger", seed=0)
    policy = RandomPlanner(env.model, num_particles=20)
    td = env.step_mdp(env.step(policy(env.reset())))
    policy(td.clone())
    with pytest.raises(RuntimeError, match="the same step twice"):
        policy(td.clone())


# ---------------------------------------------------------------------- SerialEnv.model
@pytest.mark.parametrize("cls", [RandomPlanner, POMCPPlanner, VOPPPlanner, GreedyPlanner])
def test_serial_env_model_list_gets_a_pointer_to_make_model(cls):
    env = SerialEnv(2, functools.partial(make, "tiger"))
    env.reset()  # starts the sub-envs
    models = env.model
    assert isinstance(models, list) and len(models) == 2
    with pytest.raises(TypeError, match=r"got a list of 2 .*SerialEnv/ParallelEnv.*make_model"):
        cls(models)
    cls(models[0])  # one model: fine
    env.close()


# ---------------------------------------------------------------------- gymnasium
def test_importing_the_package_registers_the_gymnasium_ids():
    for gym_id in GYM_IDS:
        gymnasium.registry.pop(gym_id, None)
    with pytest.raises(gymnasium.error.Error):
        gymnasium.make("torchrl_voila/Navigation-v0")
    importlib.reload(torchrl_voila)
    env = gymnasium.make("torchrl_voila/Navigation-v0")
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)


@pytest.mark.parametrize("gym_id", sorted(GYM_IDS))
def test_torchrl_gym_env_wraps_every_id(gym_id):
    env = GymEnv(gym_id)
    check_env_specs(env)
    assert env.rollout(3).batch_size == torch.Size([3])


def test_gym_wrapper_takes_a_device():
    env = gymnasium.make("torchrl_voila/Tiger-v0", device="cpu")
    assert env.unwrapped.model.device == torch.device("cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="'cuda' is not available"):
            POMDPGymEnv("tiger", device="cuda")
