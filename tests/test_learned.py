"""LearnedPOMDPModel: the model contract with (untrained) tiny networks."""
from __future__ import annotations

import json
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_voila.envs import LearnedPOMDPModel, POMDPEnv, POMDPInputError, make
from torchrl_voila.envs.model import POMDPModel
from torchrl_voila.envs.problems import FloorPositioning, Tiger
from torchrl_voila.modules import Generator, LikelihoodEnsemble, LikelihoodModel, ParticleFilter
from torchrl_voila.planners import RandomPlanner
from torchrl_voila.trainers.checkpoint import CheckpointError

TINY = dict(hidden_dim=16, num_layers=2)
KWARGS = {
    "transition_generator": dict(sample_dim=2, cond_dim=2, num_actions=9, **TINY),
    "observation_generator": dict(sample_dim=4, cond_dim=2, num_actions=9, **TINY),
    "likelihood": dict(state_dim=2, num_actions=9, obs_dim=4, **TINY),
}


def tiny_model(seed: int = 0, **kwargs) -> LearnedPOMDPModel:
    torch.manual_seed(seed)
    return LearnedPOMDPModel(
        FloorPositioning(seed=0),
        Generator(**KWARGS["transition_generator"]),
        Generator(**KWARGS["observation_generator"]),
        LikelihoodModel(**KWARGS["likelihood"]),
        network_kwargs=KWARGS,
        problem={"name": "floor_positioning", "kwargs": {}},
        **kwargs,
    )


def _step(model, n=64, seed=0):
    td = model.initial_belief(n, generator=torch.Generator().manual_seed(seed))
    td["action"] = torch.arange(n) % model.num_actions
    return model.step(td, generator=torch.Generator().manual_seed(seed + 1))


def test_specs_and_task_knowledge_come_from_the_task():
    model, task = tiny_model(), FloorPositioning()
    assert model.state_spec == task.state_spec and model.observation_spec == task.observation_spec
    assert model.action_spec == task.action_spec
    assert (model.discount, model.max_episode_steps, model.num_actions) == (0.99, 200, 9)
    assert not model.has_discrete_observations
    with pytest.raises(NotImplementedError, match="continuous"):
        model.observation_key(torch.zeros(3, 4))
    gen = torch.Generator().manual_seed(4)
    belief = model.initial_belief(32, generator=gen)
    expected = task.initial_belief(32, generator=torch.Generator().manual_seed(4))
    assert torch.equal(belief["state", "position"], expected["state", "position"])
    # the task's own heuristic and success test are used, not a learned guess
    states = belief["state"]
    assert torch.equal(model.leaf_value(states), task.leaf_value(states))
    goal = TensorDict({"position": torch.tensor([[2.0, 0.25], [0.0, 0.25]])}, [2])
    assert model.is_success(goal).tolist() == [True, False]
    # and its commitment options (VOPP's belief_leaf), so the learned model can plan with them
    assert model.num_leaf_options == task.num_leaf_options == 2
    assert torch.equal(model.leaf_option_values(states), task.leaf_option_values(states))


def test_step_shapes_bounds_rewards_and_reproducibility():
    model = tiny_model()
    out = _step(model)
    nxt = out["next"]
    assert nxt["state", "position"].shape == (64, 2) and nxt["state", "position"].dtype == torch.float32
    assert nxt["observation"].shape == (64, 4) and nxt["observation"].dtype == torch.float32
    assert nxt["reward"].shape == (64,) and nxt["terminated"].dtype == torch.bool
    assert model.state_spec.is_in(nxt["state"])  # projected into the world even when untrained
    reward, terminated = model.task_model.reward_and_termination(out["state"], out["action"], nxt["state"])
    assert torch.equal(nxt["reward"], reward) and torch.equal(nxt["terminated"], terminated)
    # s' = f_T(s, a, omega) with omega from the generator: same seed, same sample
    again = _step(model)["next"]
    assert torch.equal(again["state", "position"], nxt["state", "position"])
    assert torch.equal(again["observation"], nxt["observation"])
    other = _step(model, seed=5)["next"]
    assert not torch.equal(other["observation"], nxt["observation"])


def test_step_uses_the_networks_on_flat_vectors():
    model = tiny_model(observation_check=0.0)  # l alone (the check has its own test)
    td = model.initial_belief(8, generator=torch.Generator().manual_seed(0))
    td["action"] = torch.full((8,), 2)
    gen = torch.Generator().manual_seed(11)
    nxt = model.step(td, generator=gen)["next"]
    gen.manual_seed(11)
    omega_t, omega_z = torch.randn(8, 2, generator=gen), torch.randn(8, 4, generator=gen)
    with torch.no_grad():
        expected_state = model.transition_generator(td["state", "position"], td["action"], omega_t)
        expected_state = torch.minimum(expected_state.clamp(min=0), torch.tensor([2.0, 1.0]))
        expected_obs = model.observation_generator(expected_state, td["action"], omega_z)
        logit = model.likelihood(expected_state, td["action"], expected_obs)
    assert torch.allclose(nxt["state", "position"], expected_state)
    assert torch.allclose(nxt["observation"], expected_obs)
    log_prob = model.observation_log_prob(nxt["state"], td["action"], nxt["observation"])
    assert log_prob.shape == (8,) and torch.allclose(log_prob, model.likelihood_exponent * logit)


def test_likelihood_exponent_tempers_every_weight_and_travels_with_the_model(tmp_path):
    model = tiny_model(observation_check=0.0)
    nxt = _step(model, n=16)["next"]
    action = torch.arange(16) % 9
    raw = model.likelihood(nxt["state", "position"], action, nxt["observation"])
    assert model.likelihood_exponent == 0.3  # the default
    for beta in (1.0, 0.5, 0.3):
        model.likelihood_exponent = beta
        got = model.observation_log_prob(nxt["state"], action, nxt["observation"])
        assert torch.allclose(got, beta * raw)
    model.likelihood_exponent = 0.5
    model.save(tmp_path / "m.pt")
    assert LearnedPOMDPModel.load(tmp_path / "m.pt").likelihood_exponent == 0.5
    assert LearnedPOMDPModel.load(tmp_path / "m.pt", likelihood_exponent=1.0).likelihood_exponent == 1.0
    for bad in (0.0, -0.5, 1.5, float("nan")):
        with pytest.raises(ValueError, match="likelihood_exponent must be in"):
            tiny_model(likelihood_exponent=bad)


def test_residual_transition_adds_the_generated_step_to_the_state(tmp_path):
    model = tiny_model(transition_residual=True)
    td = model.initial_belief(8, generator=torch.Generator().manual_seed(0))
    td["action"] = torch.full((8,), 2)
    gen = torch.Generator().manual_seed(11)
    nxt = model.step(td, generator=gen)["next"]
    gen.manual_seed(11)
    omega_t = torch.randn(8, 2, generator=gen)
    with torch.no_grad():
        step = model.transition_generator(td["state", "position"], td["action"], omega_t)
    expected = torch.minimum((td["state", "position"] + step).clamp(min=0), torch.tensor([2.0, 1.0]))
    assert torch.allclose(nxt["state", "position"], expected)
    # the flag travels with the saved model; without it the same networks give s' = f_T directly
    model.save(tmp_path / "m.pt")
    assert LearnedPOMDPModel.load(tmp_path / "m.pt").transition_residual is True
    direct = tiny_model(transition_residual=False)
    assert not torch.allclose(direct.step(td, generator=torch.Generator().manual_seed(11))["next", "state", "position"],
                              nxt["state", "position"])


def test_pomdp_env_over_the_learned_model_passes_check_env_specs():
    env = POMDPEnv(tiny_model(), batch_size=[4], seed=0)
    check_env_specs(env)
    rollout = env.rollout(6, break_when_any_done=False)  # untrained f_T may jump into a goal
    assert rollout["next", "observation"].shape == (4, 6, 4)


def test_particle_filter_and_belief_policy_run_unchanged():
    model = tiny_model()
    pf = ParticleFilter(model)
    belief = model.initial_belief(128, task=model.sample_task(3))
    observation = model.task_model.wall_distances(belief["state", "position"][:, 0])
    new, ess = pf.update(belief, torch.tensor([0, 4, 8]), observation, generator=torch.Generator().manual_seed(0))
    assert new.batch_size == (3, 128) and ess.shape == (3,)
    assert torch.isfinite(new["state", "position"]).all() and torch.all((ess >= 1) & (ess <= 128))
    with pytest.raises(POMDPInputError):
        pf.update(belief, torch.tensor([0, 4, 8]), observation[:, :3])
    # a belief-tracking policy with the learned model acts in the real env
    env = make("floor_positioning", seed=0)
    rollout = env.rollout(4, policy=RandomPlanner(model, num_particles=64, seed=0))
    assert rollout["action"].shape == (4,)


def test_filter_proposal_skips_f_z_and_rejuvenation_reuses_its_likelihood():
    model = tiny_model(rejuvenation_scale=0.05)
    model.likelihood = LikelihoodEnsemble(state_dim=2, num_actions=9, obs_dim=4, members=3, hidden_dim=16,
                                          fourier_features=4).eval()
    calls = {"f_Z": 0, "l": 0}
    model.observation_generator.register_forward_hook(lambda *_: calls.__setitem__("f_Z", calls["f_Z"] + 1))
    grouped = model.likelihood.grouped_logits

    def counted(*args):
        calls["l"] += 1
        return grouped(*args)

    model.likelihood.grouped_logits = counted
    belief = model.initial_belief(256, task=model.sample_task(2))
    action, observation = torch.tensor([1, 6]), torch.rand(2, 4)
    proposal = model.propose(belief, action, observation, generator=torch.Generator().manual_seed(0))
    assert calls == {"f_Z": 0, "l": 1}
    # the weight is the tempered likelihood of the proposed state; the proposal is f_T's step
    expected = model.observation_log_prob(proposal["state"], action[:, None].expand(2, 256),
                                          observation[:, None].expand(2, 256, 4))
    torch.testing.assert_close(proposal["log_weight"], expected, atol=1e-5, rtol=1e-5)
    assert torch.equal(proposal["log_likelihood"], proposal["log_weight"])
    td = TensorDict({"state": belief["state"], "action": action[:, None].expand(2, 256)}, [2, 256])
    stepped = model.step(td, generator=torch.Generator().manual_seed(0))["next"]
    assert torch.equal(stepped["state", "position"], proposal["state", "position"])  # omega_T drawn first
    _, terminal = model.reward_and_termination(belief["state"], td["action"], proposal["state"])
    assert torch.equal(proposal["terminated"], terminal)
    # rejuvenation given l(s) computes l at the moves only, and moves exactly as without it
    calls["l"] = 0
    given = model.rejuvenate(belief, action, observation, generator=torch.Generator().manual_seed(1),
                             log_likelihood=model._grouped_log_prob(belief["state"], action, observation))
    assert calls["l"] == 2  # the argument's, then the moves'
    calls["l"] = 0
    recomputed = model.rejuvenate(belief, action, observation, generator=torch.Generator().manual_seed(1))
    assert calls["l"] == 2
    assert torch.equal(given["state", "position"], recomputed["state", "position"])
    assert not torch.equal(given["state", "position"], belief["state", "position"])
    # a whole filter update: one likelihood pass to weigh, one for the moves; never f_Z
    calls.update({"f_Z": 0, "l": 0})
    ParticleFilter(model).update(belief, action, observation, generator=torch.Generator().manual_seed(2))
    assert calls == {"f_Z": 0, "l": 2}


def test_save_load_round_trip_and_damaged_files(tmp_path):
    model = tiny_model(seed=3)
    path = tmp_path / "learned_model.pt"
    model.save(path)
    loaded = LearnedPOMDPModel.load(path)  # the task model is rebuilt from the recorded problem
    assert isinstance(loaded.task_model, FloorPositioning)
    a, b = _step(model)["next"], _step(loaded)["next"]
    assert torch.equal(a["state", "position"], b["state", "position"])
    assert torch.equal(a["observation"], b["observation"])
    assert torch.equal(
        model.observation_log_prob(a["state"], torch.zeros(64, dtype=torch.long), a["observation"]),
        loaded.observation_log_prob(a["state"], torch.zeros(64, dtype=torch.long), a["observation"]),
    )
    path.write_bytes(path.read_bytes()[:200])  # truncated
    with pytest.raises(CheckpointError, match="learned_model.pt is corrupt or truncated"):
        LearnedPOMDPModel.load(path)
    unsaveable = LearnedPOMDPModel(FloorPositioning(), model.transition_generator, model.observation_generator,
                                   model.likelihood)
    with pytest.raises(ValueError, match="network_kwargs"):
        unsaveable.save(tmp_path / "x.pt")


def test_bad_construction_is_rejected():
    nets = (Generator(2, 2, 9, **TINY), Generator(4, 2, 9, **TINY), LikelihoodModel(2, 9, 4, **TINY))
    class _NoRewards(Tiger):  # a task that does not know its rewards as a function of (s, a, s')
        reward_and_termination = POMDPModel.reward_and_termination

    with pytest.raises(TypeError, match="reward_and_termination"):
        LearnedPOMDPModel(_NoRewards(), *nets)
    with pytest.raises(ValueError, match="observation_generator.sample_dim is 3"):
        LearnedPOMDPModel(FloorPositioning(), nets[0], Generator(3, 2, 9, **TINY), nets[2])
    with pytest.raises(ValueError, match="5 actions"):
        LearnedPOMDPModel(FloorPositioning(), Generator(2, 2, 5, **TINY), nets[1], nets[2])
    with pytest.raises(TypeError, match="real problem"):
        LearnedPOMDPModel(tiny_model(), *nets)


class _PeakedLikelihood(torch.nn.Module):
    """``l(s', a, o) = -|s' - o[:2]|^2 / (2 sigma^2)``: a known target for the Metropolis move."""

    def __init__(self, sigma: float) -> None:
        super().__init__()
        self.sigma = sigma

    def forward(self, state, action, observation):
        return -(state - observation[..., :2]).square().sum(-1) / (2 * self.sigma**2)


def _peaked_model(scale: float, sigma: float = 0.03, exponent: float = 1.0) -> LearnedPOMDPModel:
    torch.manual_seed(0)
    return LearnedPOMDPModel(FloorPositioning(seed=0), Generator(**KWARGS["transition_generator"]),
                             Generator(**KWARGS["observation_generator"]), _PeakedLikelihood(sigma),
                             rejuvenation_scale=scale, likelihood_exponent=exponent, observation_check=0.0)


def test_rejuvenation_spreads_a_collapsed_belief_and_keeps_the_likelihood_invariant():
    centre = torch.tensor([1.0, 0.25])
    observation = torch.cat([centre, torch.zeros(2)]).unsqueeze(0)  # the likelihood's peak
    action = torch.tensor([8])
    gen = torch.Generator().manual_seed(0)
    # Particles drawn from exp(l) stay distributed as exp(l) (a Metropolis move with a flat prior).
    model = _peaked_model(scale=0.02)  # untrained normalisers: std 1, so 2 cm moves
    start = centre + 0.03 * torch.randn(1, 20000, 2, generator=gen)
    belief = TensorDict({"state": {"position": start}}, [1, 20000])
    for _ in range(20):
        belief = model.rejuvenate(belief, action, observation, generator=gen)
    position = belief["state", "position"][0]
    assert (position - centre).mean(0).abs().max() < 0.002
    assert torch.allclose(position.std(0), torch.full((2,), 0.03), rtol=0.06)
    # With the tempered likelihood exp(l)^0.25 the invariant cloud is twice as wide.
    tempered = _peaked_model(scale=0.04, exponent=0.25)
    wide = TensorDict({"state": {"position": centre + 0.06 * torch.randn(1, 20000, 2, generator=gen)}}, [1, 20000])
    for _ in range(20):
        wide = tempered.rejuvenate(wide, action, observation, generator=gen)
    assert torch.allclose(wide["state", "position"][0].std(0), torch.full((2,), 0.06), rtol=0.06)
    # A belief collapsed onto one point 5 cm from the peak spreads out and moves towards it.
    collapsed = TensorDict({"state": {"position": (centre + torch.tensor([0.05, 0.0])).expand(1, 4000, 2).clone()}},
                           [1, 4000])
    once = model.rejuvenate(collapsed, action, observation, generator=gen)["state", "position"][0]
    assert once.unique(dim=0).shape[0] > 1000
    spread = collapsed
    for _ in range(30):
        spread = model.rejuvenate(spread, action, observation, generator=gen)
    assert (spread["state", "position"][0] - centre).norm(dim=-1).mean() < 0.045
    # scale 0 leaves the belief alone; negative scales are refused
    off = _peaked_model(scale=0.0)
    assert torch.equal(off.rejuvenate(collapsed, action, observation)["state", "position"],
                       collapsed["state", "position"])
    with pytest.raises(ValueError, match="rejuvenation_scale"):
        _peaked_model(scale=-0.1)


def test_rejuvenation_never_moves_a_particle_into_a_terminal_state(tmp_path):
    model = tiny_model(rejuvenation_scale=0.06)
    model.likelihood = _PeakedLikelihood(10.0)  # nearly flat: almost every proposal is accepted
    near_goal = torch.tensor([1.88, 0.25])  # 12 cm from the bottom floor's goal centre (radius 10 cm)
    belief = TensorDict({"state": {"position": near_goal.expand(1, 4000, 2).clone()}}, [1, 4000])
    observation = torch.zeros(1, 4)
    out = model.rejuvenate(belief, torch.tensor([0]), observation, generator=torch.Generator().manual_seed(0))
    position = out["state", "position"][0]
    in_goal = (position - torch.tensor([2.0, 0.25])).norm(dim=-1) <= 0.1
    assert not in_goal.any() and (position != near_goal).any(-1).float().mean() > 0.5
    # the scale travels with the saved model and can be overridden when loading
    model = tiny_model(rejuvenation_scale=0.05)
    model.save(tmp_path / "m.pt")
    assert LearnedPOMDPModel.load(tmp_path / "m.pt").rejuvenation_scale == 0.05
    assert LearnedPOMDPModel.load(tmp_path / "m.pt", rejuvenation_scale=0.0).rejuvenation_scale == 0.0


class _SideObservation(torch.nn.Module):
    """``f_Z``: reading 0 is 1 above ``y = 0.5`` and 0 below (a wall the likelihood cannot see)."""

    def forward(self, cond, action, noise):
        return torch.nn.functional.pad((cond[:, 1:2] > 0.5).float(), (0, 3)) + 0 * noise


def _side_model(check: float, penalty: float = 10.0, scale: float = 0.02) -> LearnedPOMDPModel:
    torch.manual_seed(0)
    return LearnedPOMDPModel(FloorPositioning(seed=0), Generator(**KWARGS["transition_generator"]), _SideObservation(),
                             _PeakedLikelihood(10.0), rejuvenation_scale=scale, likelihood_exponent=1.0,
                             observation_check=check, observation_check_penalty=penalty)


def test_observation_check_penalises_states_whose_f_z_prediction_misses(tmp_path):
    model = _side_model(check=0.2, penalty=10.0)  # no normalisers: feature std 1
    y = torch.tensor([0.3, 0.49, 0.51, 0.7])
    states = TensorDict({"position": torch.stack([torch.ones(4), y], -1)}, [4])
    action = torch.zeros(4, dtype=torch.long)
    for reading, below, above in ((1.0, 10.0, 0.0), (0.0, 0.0, 10.0), (0.3, 5.0, 10.0), (0.75, 10.0, 2.5)):
        # a miss of 0 costs nothing, of 2 * 0.2 or more the full 10 nats, in between (miss / 0.2 - 1) * 10
        observation = torch.tensor([[reading, 0.0, 0.0, 0.0]]).expand(4, 4)
        got = model.observation_log_prob(states, action, observation)
        raw = model.likelihood(states["position"], action, observation)
        assert torch.allclose(raw - got, torch.tensor([below, below, above, above]), atol=1e-5)
    # Rejuvenation with a flat l: 2 cm moves from just above the wall. With the check the
    # cloud stays above it; without, a third of it wanders below.
    observation = torch.tensor([[1.0, 0.0, 0.0, 0.0]])
    start = TensorDict({"state": {"position": torch.tensor([1.0, 0.505]).expand(1, 4000, 2).clone()}}, [1, 4000])
    below = {}
    for check in (0.2, 0.0):
        belief, gen, m = start, torch.Generator().manual_seed(0), _side_model(check=check)
        for _ in range(20):
            belief = m.rejuvenate(belief, torch.tensor([8]), observation, generator=gen)
        below[check] = (belief["state", "position"][0, :, 1] < 0.5).float().mean().item()
    assert below[0.2] < 0.01 and below[0.0] > 0.3
    # saved with the model, overridable on load, bad values refused
    model = tiny_model(observation_check=0.7, observation_check_penalty=4.0)
    model.save(tmp_path / "m.pt")
    loaded = LearnedPOMDPModel.load(tmp_path / "m.pt")
    assert (loaded.observation_check, loaded.observation_check_penalty) == (0.7, 4.0)
    assert LearnedPOMDPModel.load(tmp_path / "m.pt", observation_check=0.0).observation_check == 0.0
    for bad in ({"observation_check": -1.0}, {"observation_check_penalty": float("nan")}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            tiny_model(**bad)
    with pytest.raises(TypeError, match="unknown options.*likelihood_exponnet"):
        LearnedPOMDPModel.load(tmp_path / "m.pt", likelihood_exponnet=0.5)



def test_transition_temperature_scales_f_t_noise(tmp_path):
    n = 64
    td = tiny_model().initial_belief(n, generator=torch.Generator().manual_seed(0))
    td["action"] = torch.arange(n) % 9
    steps = {}
    for tau in (1.0, 0.5, 0.0):
        model = tiny_model(transition_temperature=tau)
        steps[tau] = [model.step(td.clone(), generator=torch.Generator().manual_seed(k))["next"] for k in (1, 2)]
        # exactly s' = f_T(s, a, tau * omega), with omega the first draw from the generator
        omega = torch.randn(n, 2, generator=torch.Generator().manual_seed(1))
        expected = model.state_codec.decode(
            model.transition_generator(model.state_codec.encode(td["state"]), td["action"], tau * omega))
        assert torch.allclose(steps[tau][0]["state", "position"], expected["position"])
    # tau = 0: the same transition whatever the noise, while observations stay random
    deterministic = steps[0.0]
    assert torch.equal(deterministic[0]["state", "position"], deterministic[1]["state", "position"])
    assert not torch.equal(deterministic[0]["observation"], deterministic[1]["observation"])
    assert not torch.equal(steps[1.0][0]["state", "position"], steps[1.0][1]["state", "position"])
    # saved with the model, overridable on load, bad values refused
    tiny_model(transition_temperature=0.25).save(tmp_path / "m.pt")
    assert LearnedPOMDPModel.load(tmp_path / "m.pt").transition_temperature == 0.25
    assert LearnedPOMDPModel.load(tmp_path / "m.pt", transition_temperature=1.0).transition_temperature == 1.0
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="transition_temperature"):
            tiny_model(transition_temperature=bad)

def test_vopp_plans_with_the_learned_model():
    from torchrl_voila.planners import VOPPPlanner

    model = tiny_model()
    env = make("floor_positioning", seed=0)
    for belief_leaf in (False, True):  # True: the task's commitment options on learned states
        policy = VOPPPlanner(model, time_budget=0.05, num_simulations=256, num_particles=256, seed=0,
                             belief_leaf=belief_leaf)
        rollout = env.rollout(2, policy=policy)  # continuous observations: VOPP's progressive widening
        assert rollout["action"].shape == (2,)
        assert bool(((rollout["action"] >= 0) & (rollout["action"] < 9)).all())


def _benchmark_script(name: str = "learned_model_accuracy"):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_accuracy_benchmark_ranks_with_the_exact_likelihood_and_runs_end_to_end(tmp_path):
    script = _benchmark_script()
    task = FloorPositioning(seed=0)
    gen = torch.Generator().manual_seed(0)
    states = task.initial_belief(64, generator=gen)["state"]
    actions = torch.randint(9, (64,), generator=gen)
    observations = task.step(TensorDict({"state": states, "action": actions}, [64]), generator=gen)["next", "observation"]
    # Separate the exact likelihood's (near-perfect) ranking from an uninformative one.
    auc, top1 = script.ranking(script.pair_scores(task.observation_log_prob, states, actions, observations, 64))
    assert auc > 0.9 and top1 > 0.1  # chance: 0.5 and 1/64; candidates from the start region: close, and mirrored across floors
    constant = lambda s, a, o: torch.zeros(a.shape[0])  # noqa: E731
    assert script.ranking(script.pair_scores(constant, states, actions, observations, 64))[0] == pytest.approx(0.5)
    # Spurious evidence: zero for the exact likelihood against itself; a state-dependent
    # offset shows up in full on the pairs the exact likelihood cannot separate.
    exact = script.pair_scores(task.observation_log_prob, states, actions, observations, 64)
    error, count = script.spurious_evidence(exact, exact)
    assert count > 0 and error == 0.0
    offset = torch.where(task.floor_index(states["position"]) == 1, 2.0, 0.0).double()
    error, _ = script.spurious_evidence(exact + offset.unsqueeze(0), exact)
    mirrored = (exact.diagonal().unsqueeze(1) - exact).abs() < 1.0
    floors_differ = offset.unsqueeze(1) != offset.unsqueeze(0)  # [j, i]: rows j, columns i
    expected = (2.0 * (mirrored & floors_differ & ~torch.eye(64, dtype=torch.bool))).double()
    assert error == pytest.approx(float(expected[mirrored & ~torch.eye(64, dtype=torch.bool)].mean()))
    # The whole script on an untrained tiny model: held-out data, figures, an atomic JSON.
    path = tmp_path / "learned_model.pt"
    tiny_model().save(path)
    out = tmp_path / "accuracy.json"
    assert script.main(["--run", str(path), "--transitions", "600", "--candidates", "32", "--json", str(out)]) == 0
    import json

    figures = json.loads(out.read_text())
    assert figures["held_out_transitions"] == 600 and figures["true_dynamics_deterministic"] is True
    assert figures["likelihood_auc_exact"] > 0.95
    # an untrained likelihood ranks the true states no better than chance, far below the exact one
    assert figures["likelihood_auc_learned"] < 0.8 < figures["likelihood_auc_exact"]
    assert figures["transition_error_mean"] > 0 and figures["likelihood_candidates"] == 32
    # held-out states from the whole world: no two of 32 look alike, so no spurious-evidence figure
    assert figures["hard_pairs"] == 0 and math.isnan(figures["spurious_evidence_nats"])
    # states from the task's start (both floors, mirrored): with every transition a candidate, the
    # hard pairs are those the exact likelihood separates by < 1 nat, whatever the candidates' order
    step = task.step(TensorDict({"state": states, "action": actions}, [64]), generator=gen)
    start_data = TensorDict({"state": states, "action": actions, "next": step["next"]}, [64])
    exact_next = script.pair_scores(task.observation_log_prob, step["next", "state"], actions,
                                    step["next", "observation"], 64)
    hard = script.spurious_evidence(exact_next, exact_next)[1]
    start_figures = script.evaluate_accuracy(tiny_model(), start_data, candidates=64, seed=0)
    assert start_figures["hard_pairs"] == hard > 0 and start_figures["spurious_evidence_nats"] > 0


def test_stalled_moves_counts_blocked_moves_and_ignores_no_op_actions():
    stalled_moves = _benchmark_script().stalled_moves
    # FloorPositioning: moving south from just above the middle wall is blocked; STAY never moves.
    task = FloorPositioning(seed=0)
    position = torch.tensor([[1.0, 0.52], [1.0, 0.52], [1.0, 0.8], [1.0, 0.8], [1.0, 0.8], [1.0, 0.8]])
    action = torch.tensor([6, 6, 0, 8, 8, 6])  # south (blocked), south (blocked), east, stay, stay, south
    step = task.step(TensorDict({"state": {"position": position}, "action": action}, [6]))
    true_next = step["next", "state", "position"]
    assert torch.equal(true_next[:2], position[:2]) and true_next[2, 0] > 1.0
    walks_through = true_next.clone()
    walks_through[:2, 1] -= 0.05  # a learned f_T that ignores the wall
    out = stalled_moves(position, true_next, walks_through, action)
    assert out == {"stalled_moves": 2, "stalled_recall_learned": 0.0, "false_stall_rate_learned": 0.0}
    half = true_next.clone()
    half[0, 1] -= 0.05
    out = stalled_moves(position, true_next, half, action)
    assert out["stalled_recall_learned"] == 0.5 and out["false_stall_rate_learned"] == 0.0
    frozen = position.clone()  # a learned f_T that never moves
    assert stalled_moves(position, true_next, frozen, action)["false_stall_rate_learned"] == 1.0


class _FloorBiasedLikelihood(FloorPositioning):
    """The true sensor plus one nat of spurious evidence for the top floor at every update."""

    def _observation_log_prob(self, next_state, action, observation):
        top = (next_state["position"][..., 1] > 0.5).float()
        return super()._observation_log_prob(next_state, action, observation) + top


def test_floor_belief_drift_benchmark_flags_spurious_floor_evidence(tmp_path):
    script = _benchmark_script("floor_belief_drift")
    # 4,000 particles: with a 1 cm sensor fewer leave too few near the truth to keep both floors
    exact = script.belief_drift(FloorPositioning(seed=0), runs=4, steps=6, particles=4000)
    # the exact filter stays unsure of the floor (the runs' log-odds near 0, not counts of runs)
    assert exact["mean_abs_log_odds"] < 2.0 and 0.25 < exact["mean_true_floor_probability"] < 0.75
    # the true dynamics with a likelihood that favours the top floor: after 6 steps the
    # bottom-floor runs (half of them) give their own floor about e^-6 of the mass
    biased = script._Hybrid(FloorPositioning(seed=0), _FloorBiasedLikelihood(seed=0))
    drift = script.belief_drift(biased, runs=4, steps=6, particles=4000)
    assert drift["mean_abs_log_odds"] > max(4.0, exact["mean_abs_log_odds"] + 3.0) and drift["runs_below_0.01"] >= 1
    path = tmp_path / "learned_model.pt"
    tiny_model().save(path)
    out = script.main(["--run", str(path), "--runs", "2", "--steps", "2", "--particles", "64",
                       "--json", str(tmp_path / "drift.json")])
    assert out["runs"] == 2 and (tmp_path / "drift.json").exists()


class _ResidualMove(torch.nn.Module):
    """``f_T`` as a residual: every action moves its full step (walls ignored), or nothing."""

    def __init__(self, moves: bool):
        super().__init__()
        self.moves = moves

    def forward(self, cond, action, noise):
        from torchrl_voila.envs.problems.floor_positioning import _DIRECTIONS

        step = 0.05 * torch.tensor(_DIRECTIONS, dtype=cond.dtype)[action]
        return step if self.moves else torch.zeros_like(step)


def test_wall_leak_benchmark_counts_crossings(tmp_path):
    script = _benchmark_script("floor_wall_leaks")
    observe, like = Generator(**KWARGS["observation_generator"]), LikelihoodModel(**KWARGS["likelihood"])
    rows = {}
    for moves in (True, False):
        model = LearnedPOMDPModel(FloorPositioning(seed=0), _ResidualMove(moves), observe, like,
                                  transition_residual=True, transition_temperature=0.5)
        rows[moves] = script.leaks(model, pushes=200, temperatures=[1.0, 0.0])
        assert model.transition_temperature == 0.5  # restored
    assert len(rows[True]) == len(script.PUSHES)
    for walks, stays in zip(rows[True], rows[False]):
        assert walks["blocked_by_the_true_model"] == 1.0  # every push is into a wall
        for tau in ("1", "0"):
            assert walks["learned"][tau] == {"crossed": 1.0, "moved": 1.0}  # a 5 cm step from <= 2 cm crosses
            assert stays["learned"][tau] == {"crossed": 0.0, "moved": 0.0}
    path = tmp_path / "learned_model.pt"
    tiny_model().save(path)
    assert script.main(["--run", str(path), "--pushes", "50", "--json", str(tmp_path / "leaks.json")]) == 0
    written = json.loads((tmp_path / "leaks.json").read_text())
    assert [r["push"] for r in written["rows"]] == [p[0] for p in script.PUSHES]
