"""The one-step-lookahead baseline: exact on a particle belief, common particles, a policy."""
import pytest
import torch
from tensordict import TensorDict

from torchrl_voila.envs import make
from torchrl_voila.envs.problems import RockSample, Tiger
from torchrl_voila.planners import GreedyPlanner
from torchrl_voila.planners.greedy import one_step_values


def tiger_belief(p_left: float, num_particles: int) -> TensorDict:
    left = round(p_left * num_particles)
    tiger = torch.cat([torch.zeros(left, dtype=torch.long), torch.ones(num_particles - left, dtype=torch.long)])
    return TensorDict({"state": TensorDict({"tiger": tiger}, [num_particles])}, [num_particles]).unsqueeze(0)


def test_exhaustive_one_step_on_tiger_equals_the_hand_computed_values():
    # Tiger's leaf is 0, so Q(a) = E_b[R(s, a)]: listen -1; open the left door
    # 0.7 * -100 + 0.3 * 10 = -67; open the right one 0.7 * 10 + 0.3 * -100 = -23.
    q = one_step_values(Tiger(seed=0), tiger_belief(0.7, 1000), None)
    assert q.tolist() == [[-1.0, -67.0, -23.0]]


def test_sampled_one_step_converges_to_the_exhaustive_values():
    model = Tiger(seed=0)
    belief = tiger_belief(0.3, 1000)
    exact = one_step_values(model, belief, None)
    sampled = one_step_values(model, belief, 20_000, generator=torch.Generator().manual_seed(1))
    # Standard error of an opening estimate: 110 * sqrt(0.21 / 20000) ~ 0.36.
    assert torch.allclose(sampled, exact, atol=1.5)
    assert not torch.equal(sampled, exact)


def test_one_step_matches_a_per_action_reference_with_leaf_values():
    # RockSample moves are deterministic and its leaf (walk east and exit) is a function of the
    # state, so stepping every particle with each action in turn through the public API gives
    # the same numbers.
    model = RockSample(n=5, k=3, seed=0)
    belief = model.initial_belief(64, generator=torch.Generator().manual_seed(0)).unsqueeze(0)
    q = one_step_values(model, belief, None)
    reference = []
    for action in range(model.num_actions):
        td = belief[0].clone()
        td["action"] = torch.full((64,), action, dtype=torch.long)
        out = model.step(td)
        alive = ~out["next", "terminated"].reshape(-1)
        leaf = model.leaf_value(out["next", "state"], 1).double()
        value = out["next", "reward"].reshape(-1).double() + model.discount * torch.where(alive, leaf, 0.0)
        reference.append(value.mean())
    assert torch.allclose(q[0], torch.stack(reference), atol=1e-9)


def test_every_action_meets_the_same_particles():
    # A belief whose particles differ wildly but equally for every action: with common
    # particles the action gaps are exact even with few samples.
    model = Tiger(seed=0)
    q = one_step_values(model, tiger_belief(1.0, 10), 3, generator=torch.Generator().manual_seed(0))
    assert q.tolist() == [[-1.0, -100.0, 10.0]]


def test_greedy_planner_plays_tiger_sensibly():
    env = make("tiger", batch_size=[2], seed=0)
    policy = GreedyPlanner(env.model, num_particles=2000, seed=0)
    assert policy.num_samples == 4000
    td = env.rollout(1, policy=policy)
    assert td["action"][:, 0].tolist() == [0, 0]  # listen at the uniform belief
    assert td["root_value"][:, 0].tolist() == [-1.0, -1.0]


def test_greedy_planner_caps_its_model_steps_on_large_action_sets():
    model = make("mars", n=5, m=3).model
    assert GreedyPlanner(model).num_samples == 100_000 // model.num_actions


@pytest.mark.parametrize("bad", [0, -3, 2.5])
def test_bad_sample_counts_are_refused(bad):
    with pytest.raises(ValueError, match="num_samples"):
        GreedyPlanner(Tiger(), num_samples=bad)


@pytest.mark.parametrize("planner", ["greedy", "vopp"])
def test_non_finite_rewards_are_an_error_naming_the_model(planner):
    from torchrl_voila.envs.validation import NonFiniteModelError
    from torchrl_voila.planners import VOPPPlanner

    class NaNTiger(Tiger):
        def _step(self, state, action, generator):
            out = super()._step(state, action, generator)
            out["reward"] = torch.where(action == 1, float("nan"), out["reward"])
            return out

    env = make("tiger", seed=0)
    model = NaNTiger(seed=0)
    policy = (GreedyPlanner(model, num_particles=100) if planner == "greedy"
              else VOPPPlanner(model, num_iterations=2, num_simulations=50, num_particles=100))
    with pytest.raises(NonFiniteModelError, match="NaNTiger"):
        env.rollout(1, policy=policy)
