"""The spec-aware codec, the problems' leaf declarations, and learned models beyond FloorPositioning."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Binary, Bounded, Categorical, Composite, OneHot, Unbounded

from torchrl_voila.data import SpecCodec
from torchrl_voila.data.codec import state_codecs
from torchrl_voila.envs import make_model
from torchrl_voila.envs.learned import LearnedPOMDPModel
from torchrl_voila.envs.problems import MARS, Navigation, RockSample, Tiger
from torchrl_voila.envs.problems.navigation import GOAL_CELL, goal_distance_field, unpack_rows
from torchrl_voila.modules import Generator, LikelihoodModel


# ---------------------------------------------------------------------------- codec
def _every_kind() -> Composite:
    return Composite(
        position=Bounded(low=torch.zeros(2), high=torch.tensor([2.0, 1.0]), shape=(2,)),
        count=Bounded(-1, 6, shape=(3,), dtype=torch.int64),  # numeric integer: rounded
        cell=Categorical(5, shape=(2,)),  # one-hot per element
        flag=Categorical(2, shape=(), dtype=torch.bool),  # a bit
        bits=Binary(n=4, shape=(4,), dtype=torch.bool),
        rows=Bounded(0, 127, shape=(3,), dtype=torch.int16),  # declared a bitmask of 7 bits
        choice=OneHot(3),
        inner=Composite(grid=Unbounded(shape=(2, 2))),
    )


def test_codec_round_trips_every_leaf_kind_and_sizes_each_by_its_kind():
    spec = _every_kind()
    codec = SpecCodec(spec, bitmasks={"rows": 7})
    kinds = dict(zip(codec.keys, (kind for kind, _ in codec.kinds)))
    assert kinds == {"position": "continuous", "count": "continuous", "cell": "categorical", "flag": "bits",
                     "bits": "bits", "rows": "bitmask", "choice": "onehot", ("inner", "grid"): "continuous"}
    assert codec.sizes == [2, 3, 2 * 5, 1, 4, 3 * 7, 3, 4] and codec.dim == 48
    state = spec.rand((64,))
    vector = codec.encode(state)
    assert vector.shape == (64, 48) and vector.dtype == torch.float32
    back = codec.decode(vector)
    for key in spec.keys(True, True):
        assert back[key].dtype == state[key].dtype and torch.equal(back[key], state[key]), key
    # a discrete leaf's features are 0/1: one per element hot for a category, a word's bits
    cell = vector[:, 5:15].reshape(64, 2, 5)
    assert torch.equal(cell.sum(-1), torch.ones(64, 2)) and torch.equal(cell.argmax(-1), state["cell"])
    words = vector[:, 20:41].reshape(64, 3, 7)
    assert torch.equal((words * 2 ** torch.arange(7)).sum(-1).to(torch.int16), state["rows"])
    # a learned sample near a valid code decodes to it (argmax, threshold), never out of the spec
    noisy = codec.decode(vector + 0.2 * torch.randn(64, 48, generator=torch.Generator().manual_seed(0)).clamp(-2, 2))
    for key in ("cell", "flag", "bits", "rows", "choice"):
        assert torch.equal(noisy[key], state[key]), key
    wild = codec.decode(torch.randn(64, 48, generator=torch.Generator().manual_seed(1)) * 50)
    assert spec.is_in(wild)


def test_codec_selects_and_orders_leaves_and_names_bad_declarations():
    spec = _every_kind()
    codec = SpecCodec(spec, keys=["flag", "position"])
    assert codec.keys == ["flag", "position"] and codec.dim == 3
    state = spec.rand((3,))
    assert torch.equal(codec.encode(state), torch.cat([state["flag"].float().unsqueeze(-1), state["position"]], -1))
    with pytest.raises(KeyError, match="not leaves"):
        SpecCodec(spec, keys=["nowhere"])
    with pytest.raises(ValueError, match="bitmask leaf 'position'"):
        SpecCodec(spec, bitmasks={"position": 4})
    with pytest.raises(ValueError, match="Composite spec only"):
        SpecCodec(Unbounded(shape=(2,)), bitmasks={"x": 2})


@pytest.mark.parametrize(
    "model, static, derived, dims",
    [
        (Navigation(seed=0), ("occupancy", "known_obstacles"), ("goal_distance",), (507, 169)),
        (MARS(5, 3, seed=0), ("rock_x", "rock_y"), (), (2 + 2 + 3 + 2 + 3 + 3, 2 + 2 + 3 + 2)),
        (RockSample(4, 2, seed=0), (), (), (2 * 4 + 2 + 1, 2 * 4 + 2 + 1)),
        (Tiger(seed=0), (), (), (2, 2)),
    ],
    ids=["navigation", "mars", "rocksample", "tiger"],
)
def test_state_codecs_follow_the_problems_declarations(model, static, derived, dims):
    codecs = state_codecs(model)
    assert (codecs.static_keys, codecs.derived_keys) == (static, derived)
    assert (codecs.input.dim, codecs.target.dim) == dims
    assert not set(derived) & set(codecs.input.keys)  # derived leaves are never network inputs
    state = model.initial_belief(16)["state"]
    # the target (dynamic leaves) is the input's prefix: residual steps and rejuvenation rely on it
    assert torch.equal(codecs.input.encode(state)[:, : codecs.target.dim], codecs.target.encode(state))
    back = codecs.input.decode(codecs.input.encode(state))
    for key in codecs.input.keys:
        assert torch.equal(back[key], state[key]), key


@pytest.mark.parametrize("name, static", [("legged_navigation", ("wall_config",)),
                                          ("target_finding", ("box_positions", "target_position"))])
def test_robot_problems_declare_their_task_leaves_static(name, static):
    from torchrl_voila.envs import make_model

    model = make_model(name, seed=0)
    codecs = state_codecs(model)
    assert set(codecs.static_keys) == set(static)
    assert not set(static) & set(codecs.target.keys)  # a learned f_T never predicts them


def test_bad_leaf_declarations_are_named():
    class Misdeclared(Tiger):
        state_leaf_roles = {"tiger": "frozen"}

    with pytest.raises(ValueError, match="frozen"):
        state_codecs(Misdeclared())

    class AllStatic(Tiger):
        state_leaf_roles = {"tiger": "static"}

    with pytest.raises(ValueError, match="nothing to learn"):
        state_codecs(AllStatic())


def test_navigation_derives_its_distance_field_and_reuses_it_for_an_unchanged_map():
    model = Navigation(seed=0)
    state = model.initial_belief(32)["state"]
    changed = state.clone()
    changed["occupancy"][:4, 2] ^= 1  # four maps differ in one cell
    for previous in (None, state):
        derived = model.derive_state(changed.exclude("goal_distance"), previous=previous)
        assert torch.equal(derived["goal_distance"], goal_distance_field(changed["occupancy"]))


# ---------------------------------------------------------------------------- rewards
def test_tiger_reward_and_termination_match_its_steps():
    model = Tiger(seed=0)
    td = model.initial_belief(300).set("action", torch.arange(300) % 3)
    out = model.step(td)
    reward, terminated = model.reward_and_termination(td["state"], td["action"], out["next", "state"])
    assert torch.equal(reward, out["next", "reward"]) and torch.equal(terminated, out["next", "terminated"])
    assert set(reward.tolist()) == {-1.0, 10.0, -100.0}


def test_navigation_reward_is_exact_except_the_blocked_move_where_it_is_the_conditional_mean():
    model = Navigation(seed=0)
    n = 20_000
    belief = model.initial_belief(n)
    # every action from every start, and a few steps down the map so the goal and walls are met
    td = belief.set("action", torch.randint(9, (n,), generator=torch.Generator().manual_seed(0)))
    out = model.step(td)
    state, action, nxt = td["state"], td["action"], out["next", "state"]
    reward, terminated = model.reward_and_termination(state, action, nxt)
    assert torch.equal(terminated, nxt["position"] == GOAL_CELL) and torch.equal(terminated, out["next", "terminated"])
    row, col = state["position"] // 13, state["position"] % 13
    delta = torch.tensor([(-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (0, 0)])[action]
    target_row, target_col = row + delta[:, 0], col + delta[:, 1]
    off = (target_row < 0) | (target_row > 12) | (target_col < 0) | (target_col > 12)
    grid = unpack_rows(state["occupancy"])
    hit = grid[torch.arange(n), target_row.clamp(0, 12), target_col.clamp(0, 12)]
    blocked = (off | hit) & (action != 8)
    assert 1000 < int(blocked.sum()) < n - 1000  # both cases are well represented
    assert torch.equal(reward[~blocked], out["next", "reward"][~blocked])
    mean = 0.97 * -1.0 + 0.03 * -0.1
    assert torch.allclose(reward[blocked], torch.tensor(mean))
    # ... which is the mean of what the real steps paid there (binomial: 0.03 of them slipped)
    sampled = out["next", "reward"][blocked]
    assert abs(float(sampled.mean()) - mean) < 4 * 0.9 * (0.03 * 0.97 / sampled.numel()) ** 0.5


# ---------------------------------------------------------------------------- learned models
def _untrained(task, width: int = 16) -> LearnedPOMDPModel:
    codecs = state_codecs(task)
    obs_dim = SpecCodec(task.observation_spec).dim
    torch.manual_seed(0)
    return LearnedPOMDPModel(
        task,
        Generator(codecs.target.dim, codecs.input.dim, task.num_actions, hidden_dim=width, num_layers=1),
        Generator(obs_dim, codecs.input.dim, task.num_actions, hidden_dim=width, num_layers=1),
        LikelihoodModel(codecs.input.dim, task.num_actions, obs_dim, hidden_dim=width, num_layers=1),
        rejuvenation_scale=5.0,  # big moves: rejuvenation must still leave static leaves alone
    )


@pytest.mark.parametrize("task", [Navigation(seed=0), MARS(5, 3, seed=0)], ids=["navigation", "mars"])
def test_static_leaves_are_bitwise_unchanged_by_the_learned_transition_and_rejuvenation(task):
    model = _untrained(task)
    td = model.initial_belief(64)
    td["action"] = torch.randint(model.num_actions, (64,), generator=torch.Generator().manual_seed(0))
    out = model.step(td)
    state, nxt = td["state"], out["next", "state"]
    for key in model.static_keys:
        assert torch.equal(nxt[key], state[key]), key
    assert task.state_spec.is_in(nxt[0])
    if model.derived_keys:  # Navigation's distance field is the task's, of the (unchanged) map
        assert torch.equal(nxt["goal_distance"], goal_distance_field(nxt["occupancy"]))
    # the learned leaves did move (the untrained f_T is no identity): the test can fail
    assert any(not torch.equal(nxt[key], state[key]) for key in model.target_codec.keys)
    belief = td.select("state").reshape(4, 16)
    moved = model.rejuvenate(belief, td["action"][:4], out["next", "observation"][:4])
    for key in model.static_keys:
        assert torch.equal(moved["state", key], belief["state", key]), key


def test_learned_model_of_tiger_and_navigation_take_rewards_from_the_task():
    for task in (Tiger(seed=0), Navigation(seed=0)):
        model = _untrained(task)
        td = model.initial_belief(32)
        td["action"] = torch.randint(model.num_actions, (32,), generator=torch.Generator().manual_seed(1))
        out = model.step(td)
        reward, terminated = task.reward_and_termination(td["state"], td["action"], out["next", "state"])
        assert torch.equal(out["next", "reward"], reward) and torch.equal(out["next", "terminated"], terminated)


@pytest.mark.slow
def test_tiger_trains_end_to_end_and_plans(tmp_path):
    """A non-FloorPositioning problem through collect -> train -> load -> VOPP, at tiny size."""
    from torchrl_voila.data import collect_transitions
    from torchrl_voila.envs import make
    from torchrl_voila.planners import VOPPPlanner
    from torchrl_voila.trainers import TrainingConfig, train_voila

    collect_transitions("tiger", 512, tmp_path / "data", envs_per_worker=16, progress=False, verbose=False)
    config = TrainingConfig(diffusion_steps=150, distill_steps=100, likelihood_steps=150, batch_size=64,
                            likelihood_batch_size=32, likelihood_ensemble=1, hidden_dim=32, num_layers=2,
                            num_ode_steps=4, distill_noise_draws=1, log_every=50, checkpoint_every=1000,
                            likelihood_neighbour_pool=256)
    summary = train_voila(tmp_path / "data", tmp_path / "run", config=config, progress=False, verbose=False,
                          logger="none")
    assert summary["deterministic_dynamics"] is False and summary["transition_temperature"] == 1.0
    model = LearnedPOMDPModel.load(summary["learned_model"])
    assert model.transition_temperature == 1.0 and model.target_codec.dim == 2
    # LISTEN keeps the tiger where it is; the learned f_T has learned that much in 150 steps
    td = model.initial_belief(2000).set("action", torch.zeros(2000, dtype=torch.long))
    kept = (model.step(td)["next", "state", "tiger"] == td["state", "tiger"]).float().mean()
    assert kept > 0.8
    # what LISTEN hears is evidence: the learned likelihood prefers the side that was heard
    tiger = TensorDict({"tiger": torch.tensor([0, 1])}, [2])
    heard_left = model.observation_log_prob(tiger, torch.zeros(2, dtype=torch.long), torch.zeros(2, dtype=torch.long))
    assert heard_left[0] > heard_left[1]
    env = make("tiger", seed=0)
    policy = VOPPPlanner(model, time_budget=0.02, num_simulations=64, num_particles=64, seed=0)
    rollout = env.rollout(3, policy=policy)
    assert rollout["action"].shape == (3,) and bool(((rollout["action"] >= 0) & (rollout["action"] < 3)).all())


@pytest.mark.parametrize("name", ["floor_positioning", "rocksample", "mars", "tiger", "navigation"])
def test_deterministic_dynamics_flags_tell_the_truth(name):
    """A problem flagged deterministic moves every state alike under any noise; the others do not."""
    model = make_model(name)
    td = model.initial_belief(4000)
    td["action"] = torch.randint(model.num_actions, (4000,), generator=torch.Generator().manual_seed(0))
    first = model.step(td.clone(), generator=torch.Generator().manual_seed(1))["next", "state"]
    second = model.step(td.clone(), generator=torch.Generator().manual_seed(2))["next", "state"]
    same = all(torch.equal(first[key], second[key]) for key in model.state_spec.keys(True, True))
    assert same is model.deterministic_dynamics
