"""The shared contract: POMDPModel, POMDPEnv, validation, registry, ParticleFilter,
BeliefPolicy and RandomPlanner, on every registered problem that imports."""
import math
import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import InitTracker, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules import RandomPolicy

from torchrl_voila.envs import POMDPEnv, POMDPInputError, POMDPModel, make, make_model, registered_problems
from torchrl_voila.envs.problems import RockSample, Tiger
from torchrl_voila.modules import ParticleFilter, effective_sample_size, multinomial_resample, systematic_resample
from torchrl_voila.planners import RandomPlanner

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
#: Small instances so that every problem's checks stay fast.
SMALL = {"mars": {"n": 5, "m": 3}, "rocksample": {"n": 5, "k": 3}}


def small_model(name, **kwargs):
    """The problem's model at a small size; skipped while its module does not exist yet."""
    try:
        return make_model(name, **SMALL.get(name, {}), **kwargs)
    except ModuleNotFoundError as error:
        if error.name and error.name.startswith("torchrl_voila.envs.problems."):
            pytest.skip(f"problem {name!r} is not implemented yet ({error.name})")
        raise


def small_env(name, **kwargs):
    small_model(name)  # skip if missing
    return make(name, **SMALL.get(name, {}), **kwargs)


class GaussianWalk(POMDPModel):
    """A tiny continuous-observation model for the contract tests: x moves by -1/+1, o = x + N(0, 1)."""

    def __init__(self, *, device="cpu", seed=0):
        super().__init__(device=device, seed=seed)
        self.discount, self.max_episode_steps = 0.9, 10
        self.state_spec = Composite(x=Unbounded(shape=(), device=self.device), device=self.device)
        self.action_spec = Categorical(2, shape=(), device=self.device)
        self.observation_spec = Unbounded(shape=(1,), device=self.device)

    def _initial_belief(self, n, task, generator):
        return TensorDict({"x": torch.randn(n, generator=generator, device=self.device)}, [n], device=self.device)

    def _step(self, state, action, generator):
        n = action.shape[0]
        x = state["x"] + 2.0 * action.float() - 1.0
        noise = torch.randn(n, 1, generator=generator, device=self.device)
        return TensorDict(
            {
                "state": {"x": x},
                "observation": x.unsqueeze(-1) + noise,
                "reward": -x.abs(),
                "terminated": torch.zeros(n, dtype=torch.bool, device=self.device),
            },
            [n],
            device=self.device,
        )

    def _observation_log_prob(self, next_state, action, observation):
        return torch.distributions.Normal(next_state["x"], 1.0).log_prob(observation[:, 0])


#: Wall-clock diagnostics: seeds cannot make them repeat.
TIMING_KEYS = ("planning_time", "belief_update_time")


def assert_same(td_a, td_b):
    assert set(td_a.keys(True, True)) == set(td_b.keys(True, True))
    for key in td_a.keys(True, True):
        if key in TIMING_KEYS:
            continue
        assert torch.equal(td_a[key], td_b[key]), key


# ---------------------------------------------------------------------- every registered problem
@pytest.mark.parametrize("name", registered_problems())
@pytest.mark.parametrize("batch_size", [(), (3,)])
def test_check_env_specs_every_problem(name, batch_size):
    check_env_specs(small_env(name, batch_size=batch_size, seed=0))
    check_env_specs(small_env(name, batch_size=batch_size, seed=0, expose_state=True))


@pytest.mark.parametrize("name", registered_problems())
def test_model_contract_every_problem(name):
    model = small_model(name, seed=0)
    assert 0.0 < model.discount <= 1.0 and model.max_episode_steps >= 1
    belief = model.initial_belief(6, task=model.sample_task(2))
    assert belief.batch_size == (2, 6)
    action = torch.randint(model.num_actions, (2, 6), generator=torch.Generator().manual_seed(0))
    td = belief.clone().set("action", action)
    nxt = model.step(td)["next"]
    assert nxt.batch_size == (2, 6)
    assert nxt["reward"].shape == (2, 6) and nxt["reward"].dtype == torch.float32
    assert nxt["terminated"].shape == (2, 6) and nxt["terminated"].dtype == torch.bool
    assert model.observation_spec.is_in(nxt["observation"].reshape(12, *model.observation_spec.shape)[0])
    log_p = model.observation_log_prob(nxt["state"], action, nxt["observation"])
    assert log_p.shape == (2, 6) and torch.isfinite(log_p).all()  # its own observation is possible
    value = model.leaf_value(nxt["state"])
    assert value.shape == (2, 6) and torch.isfinite(value).all()
    if model.has_discrete_observations:
        key = model.observation_key(nxt["observation"])
        assert key.dtype == torch.int64 and key.shape == (2, 6)
        if model.num_observation_keys is not None:
            assert 0 <= int(key.min()) and int(key.max()) < model.num_observation_keys


@pytest.mark.parametrize("name", registered_problems())
def test_random_planner_rollout_every_problem(name):
    env = small_env(name, batch_size=[2], seed=0)
    policy = RandomPlanner(env.model, num_particles=64, seed=0)
    td = env.rollout(20, policy=policy, break_when_any_done=False)
    assert td.batch_size == (2, 20)
    assert td["is_init"][:, 0].all()
    assert ((td["action"] >= 0) & (td["action"] < env.model.num_actions)).all()
    assert torch.isfinite(td["ess"]).all() and (td["ess"] >= 0).all()


@pytest.mark.parametrize("name", registered_problems())
@pytest.mark.parametrize("device", DEVICES)
def test_model_to_device_round_trip(name, device):
    model = small_model(name, seed=0)
    assert model.to("cpu") is model and model.device == torch.device("cpu")
    moved = model.to(device)
    assert moved.device.type == device and moved.generator.device.type == device
    for value in vars(moved).values():
        if isinstance(value, torch.Tensor):
            assert value.device.type == device
    belief = moved.initial_belief(8)
    td = belief.set("action", torch.zeros(8, dtype=torch.long, device=device))
    out = moved.step(td)["next"]
    assert out["reward"].device.type == device
    back = moved.to("cpu")
    out = back.step(back.initial_belief(4).set("action", torch.zeros(4, dtype=torch.long)))["next"]
    assert out["reward"].device.type == "cpu"


def test_model_to_same_device_keeps_the_random_stream():
    a, b = Tiger(seed=3), Tiger(seed=3).to("cpu")
    assert torch.equal(a.initial_belief(50)["state", "tiger"], b.initial_belief(50)["state", "tiger"])


# ---------------------------------------------------------------------- env and belief policy
@pytest.mark.parametrize(
    "model_fn", [lambda: Tiger(max_episode_steps=7), lambda: RockSample(3, 2, max_episode_steps=7)]
)
def test_rollout_with_partial_resets(model_fn):
    model = model_fn()
    env = TransformedEnv(POMDPEnv(model, batch_size=[4], seed=0), InitTracker())
    policy = RandomPlanner(env.model, num_particles=200, seed=0)
    td = env.rollout(100, policy=policy, break_when_any_done=False)
    assert td.batch_size == (4, 100)
    done = td["next", "done"].squeeze(-1)
    is_init = td["is_init"].squeeze(-1)
    # A new episode starts exactly after each done step (and at the very first step).
    assert is_init[:, 0].all()
    assert torch.equal(is_init[:, 1:], done[:, :-1])
    step_count = td["step_count"].squeeze(-1)
    assert (step_count[is_init] == 0).all() and (step_count <= 7).all()
    terminated = td["next", "terminated"].squeeze(-1)
    assert torch.equal(td["next", "truncated"].squeeze(-1), ((td["next", "step_count"].squeeze(-1) == 7) & ~terminated))
    # ESS is the full particle count at resets and never more than it.
    assert (td["ess"][is_init] == 200).all() and (td["ess"] <= 200 + 1e-3).all()
    if isinstance(model, RockSample):  # rows terminate at different times: resets were partial
        assert (is_init.any(0) & ~is_init.all(0)).any()
        # Recorded terminals survive later partial resets (no aliasing with the hidden state):
        # EAST pays +10 only when it exits, and every exit is marked terminated.
        exits = (td["action"] == 1) & (td["next", "reward"].squeeze(-1) == 10.0)
        assert exits.any() and torch.equal(terminated, exits)


def test_belief_is_reset_exactly_on_is_init_rows():
    model = RockSample(5, 3, seed=0)
    env = make("rocksample", n=5, k=3, batch_size=[4], seed=1)
    num_particles = 4000
    policy = RandomPlanner(env.model, num_particles=num_particles, seed=0)
    td = env.reset()
    for _ in range(6):
        td = policy(td)
        _, td = env.step_and_maybe_reset(td)
    td["is_init"][1] = True  # force a new episode in row 1 only (plus any natural resets)
    is_init = td["is_init"].squeeze(-1).clone()
    assert not is_init.all()
    policy(td)
    belief = policy.belief["state"]
    start = model.start
    for row in range(4):
        if is_init[row]:  # a fresh initial belief: rover at the start, rocks good w.p. 0.5
            assert (belief["position"][row] == start).all() and not belief["exited"][row].any()
            good = belief["rocks"][row].float().mean(0)
            assert ((good - 0.5).abs() < 5 * math.sqrt(0.25 / num_particles)).all()
        else:  # filtered: moves are deterministic, so every particle knows the true position
            assert (belief["position"][row] == env.true_state["position"][row]).all()
    assert not (env.true_state["position"][~is_init] == start).all(-1).all()  # not vacuous


def test_collector_with_torchrl_random_policy_and_random_planner():
    env = make("tiger", batch_size=[3], seed=0, max_episode_steps=5)
    for policy in (RandomPolicy(env.action_spec), RandomPlanner(env.model, num_particles=100, seed=0)):
        collector = Collector(env, policy, frames_per_batch=30, total_frames=60)
        batches = list(collector)
        collector.shutdown()
        assert len(batches) == 2
        for batch in batches:
            assert batch.batch_size == (3, 10)
            assert ((batch["action"] >= 0) & (batch["action"] < 3)).all()
            assert "is_init" in batch.keys()
        assert batches[0]["is_init"][:, 0].all()
        # Episodes of 5 steps: a reset every 5 frames, carried across batches.
        is_init = torch.cat([b["is_init"].squeeze(-1) for b in batches], 1)
        assert is_init[:, ::5].all() and is_init.sum() == 3 * 4
        if isinstance(policy, RandomPlanner):
            assert (batches[0]["ess"] <= 100 + 1e-3).all()


def test_seeding_determinism():
    def run(env_seed, policy_seed=0):
        env = make("rocksample", n=5, k=3, batch_size=[3], seed=env_seed, expose_state=True)
        policy = RandomPlanner(env.model, num_particles=100, seed=policy_seed)
        return env.rollout(15, policy=policy, break_when_any_done=False)

    assert_same(run(1), run(1))
    a, b = run(1), run(2)
    assert not torch.equal(a["state", "rocks"], b["state", "rocks"])
    assert not torch.equal(run(1)["action"], run(1, policy_seed=5)["action"])
    # set_seed restarts the env's stream too.
    env = make("tiger", batch_size=[2], seed=0)
    env.set_seed(4)
    first = env.rollout(15, policy=RandomPlanner(env.model, num_particles=100, seed=0))
    env.set_seed(4)
    assert_same(first, env.rollout(15, policy=RandomPlanner(env.model, num_particles=100, seed=0)))


def test_make_with_and_without_init_tracker():
    env = make("tiger", batch_size=[2], seed=0)
    assert isinstance(env, TransformedEnv) and isinstance(env.model, Tiger)
    assert "is_init" in env.reset().keys()
    bare = make("tiger", batch_size=[2], seed=0, init_tracker=False)
    assert isinstance(bare, POMDPEnv) and "is_init" not in bare.reset().keys()
    assert "state" not in env.reset().keys()  # the true state stays hidden by default
    assert "state" in make("tiger", expose_state=True).reset().keys()


# ---------------------------------------------------------------------- particle filter
def test_effective_sample_size():
    p = 50
    assert effective_sample_size(torch.zeros(p)).item() == pytest.approx(p)
    one_hot = torch.full((p,), -math.inf)
    one_hot[7] = 0.0
    assert effective_sample_size(one_hot).item() == pytest.approx(1.0)
    assert effective_sample_size(torch.full((p,), -math.inf)).item() == 0.0
    two = torch.full((p,), -math.inf)
    two[:2] = 0.0
    assert effective_sample_size(two).item() == pytest.approx(2.0)


def test_systematic_resampling_is_unbiased():
    num_particles, repeats = 8, 20_000
    weights = torch.tensor([0.31, 0.02, 0.17, 0.0, 0.25, 0.05, 0.12, 0.08])  # one zero weight
    gen = torch.Generator().manual_seed(0)
    idx = systematic_resample(weights.expand(repeats, num_particles), gen)
    counts = torch.nn.functional.one_hot(idx, num_particles).sum(1).double()  # [repeats, P]
    expected = num_particles * weights.double()
    # Systematic resampling gives each particle floor(P w) or ceil(P w) copies ...
    assert ((counts >= expected.floor() - 1e-9) & (counts <= expected.ceil() + 1e-9)).all()
    # ... with mean P w (per-draw variance <= 1/4).
    assert ((counts.mean(0) - expected).abs() < 5 * 0.5 / math.sqrt(repeats)).all()
    # Multinomial resampling: counts ~ Binomial(P, w).
    counts = torch.nn.functional.one_hot(multinomial_resample(weights.expand(repeats, num_particles), gen), num_particles).sum(1).double()
    tolerance = 5 * (expected * (1 - weights.double()) / repeats).sqrt() + 1e-9
    assert ((counts.mean(0) - expected).abs() < tolerance).all()


def rocksample_belief(model, positions, num_particles):
    belief = model.initial_belief(num_particles, task=model.sample_task(len(positions)))
    belief["state", "position"] = torch.tensor(positions).unsqueeze(1).expand(len(positions), num_particles, 2).clone()
    return belief


def test_particle_depletion_recovers_and_warns_once():
    model = RockSample(7, 8, seed=0)
    pf = ParticleFilter(model)
    num_particles = 500
    belief = rocksample_belief(model, [(3, 3), (3, 3)], num_particles)
    north = torch.tensor([0, 0])
    # GOOD after a move is impossible for every particle of row 0; row 1 observes NONE.
    observation = torch.tensor([1, 2])
    with pytest.warns(RuntimeWarning, match="depletion"):
        new, ess = pf.update(belief, north, observation)
    assert new.batch_size == belief.batch_size
    assert torch.isfinite(ess).all()
    assert ess[0].item() == 0.0  # depleted: no particle was consistent
    assert ess[1].item() == pytest.approx(num_particles)
    assert (new["state", "position"] == torch.tensor([3, 4])).all()  # propagated particles kept
    assert pf.num_depleted == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once only
        new, ess = pf.update(new, north, observation)
    assert pf.num_depleted == 2 and torch.isfinite(ess).all()


def test_particle_depletion_all_terminal_and_prior_fallback():
    model = RockSample(7, 8, seed=0)
    num_particles = 300
    east = torch.tensor([1])
    # Every particle exits, although the real episode went on (observation NONE): depleted.
    belief = rocksample_belief(model, [(6, 2)], num_particles)
    with pytest.warns(RuntimeWarning, match="depletion"):
        new, ess = ParticleFilter(model).update(belief, east, torch.tensor([2]))
    assert new.batch_size == (1, num_particles) and torch.isfinite(ess).all()
    # The row keeps its pre-step particles, not a belief of finished episodes.
    assert (new["state", "position"] == torch.tensor([6, 2])).all() and not new["state", "exited"].any()
    # depletion="prior" redraws the row from the initial belief.
    pf = ParticleFilter(model, depletion="prior")
    belief = rocksample_belief(model, [(3, 3), (4, 4)], num_particles)
    with pytest.warns(RuntimeWarning, match="depletion"):
        new, _ = pf.update(belief, torch.tensor([0, 0]), torch.tensor([1, 2]), task=model.sample_task(2))
    assert (new["state", "position"][0] == model.start).all()
    assert (new["state", "position"][1] == torch.tensor([4, 5])).all()


def test_particle_filter_survives_nan_log_likelihoods():
    class NaNLikelihood(GaussianWalk):
        def _observation_log_prob(self, next_state, action, observation):
            return torch.full_like(next_state["x"], math.nan)

    model = NaNLikelihood()
    belief = model.initial_belief(100, task=model.sample_task(2))
    with pytest.warns(RuntimeWarning, match="depletion"):
        new, ess = ParticleFilter(model).update(belief, torch.tensor([0, 1]), torch.zeros(2, 1))
    assert torch.isfinite(new["state", "x"]).all() and torch.isfinite(ess).all()


def test_particle_filter_tracks_a_continuous_state():
    """GaussianWalk from a N(0, 1) prior: after one step and one observation, the Kalman posterior."""
    model = GaussianWalk(seed=0)
    num_particles = 100_000
    belief = model.initial_belief(num_particles).unsqueeze(0)
    observation = torch.tensor([[2.0]])
    new, ess = ParticleFilter(model).update(belief, torch.tensor([1]), observation)
    x = new["state", "x"][0]
    # prior x' ~ N(1, 1), likelihood N(2; x', 1): posterior N(1.5, 0.5).
    assert abs(x.mean().item() - 1.5) < 5 * math.sqrt(0.5 / ess.item())
    assert abs(x.var().item() - 0.5) < 0.05


# ---------------------------------------------------------------------- bad input
def test_bad_actions_are_rejected_with_clear_messages():
    model = Tiger()
    belief = model.initial_belief(4)
    with pytest.raises(POMDPInputError, match="action has shape"):
        model.step(belief.clone().set("action", torch.zeros(4, 1, dtype=torch.long)).reshape(4))
    with pytest.raises(POMDPInputError, match="integer tensor"):
        model.step(belief.clone().set("action", torch.zeros(4)))
    with pytest.raises(POMDPInputError, match=r"action ids must lie in \[0, 3\), got range \[0, 3\]"):
        model.step(belief.clone().set("action", torch.tensor([0, 1, 2, 3])))
    with pytest.raises(POMDPInputError, match="action ids must lie"):
        model.step(belief.clone().set("action", torch.tensor([-1, 0, 0, 0])))
    env = make("tiger", batch_size=[3], seed=0)
    td = env.reset().set("action", torch.tensor([0, 7, 0]))
    with pytest.raises(POMDPInputError, match="action ids must lie"):
        env.step(td)


def test_bad_states_and_observations_are_rejected():
    model = Tiger()
    with pytest.raises(KeyError, match="needs keys 'state' and 'action'"):
        model.step(TensorDict({"action": torch.zeros(4, dtype=torch.long)}, [4]))
    missing = TensorDict({"state": TensorDict({}, [4]), "action": torch.zeros(4, dtype=torch.long)}, [4])
    with pytest.raises(POMDPInputError, match=r"missing keys \['tiger'\]"):
        model.step(missing)
    walk = GaussianWalk()
    belief = walk.initial_belief(3)
    action = torch.zeros(3, dtype=torch.long)
    nan_obs = torch.tensor([[0.0], [math.nan], [1.0]])
    with pytest.raises(POMDPInputError, match="NaN"):
        walk.observation_log_prob(belief["state"], action, nan_obs)
    with pytest.raises(POMDPInputError, match="observation has shape"):
        walk.observation_log_prob(belief["state"], action, torch.zeros(3))
    pf = ParticleFilter(walk)
    with pytest.raises(POMDPInputError, match="NaN"):
        pf.update(walk.initial_belief(5, task=walk.sample_task(3)), action, nan_obs)
    with pytest.raises(POMDPInputError, match="belief must have batch dims"):
        pf.update(belief, action, torch.zeros(3, 1))
    with pytest.raises(NotImplementedError, match="continuous observations"):
        walk.observation_key(torch.zeros(3, 1))


def test_registry_and_policy_errors():
    with pytest.raises(KeyError, match="unknown problem 'nope'; known problems: .*rocksample.*tiger"):
        make("nope")
    with pytest.raises(KeyError, match="unknown problem"):
        make_model("nope")
    bare = make("tiger", batch_size=[2], seed=0, init_tracker=False)
    with pytest.raises(KeyError, match="is_init.*InitTracker"):
        RandomPlanner(bare.model)(bare.reset())
    with pytest.raises(ValueError, match="num_particles"):
        RandomPlanner(Tiger(), num_particles=0)
    with pytest.raises(ValueError, match="resampling"):
        ParticleFilter(Tiger(), resampling="stratified-ish")
    with pytest.raises(TypeError, match="POMDPModel"):
        POMDPEnv(object())
