"""The categorical transition head of discrete state leaves (issue 17 items 1 and 4): a
TransitionClassifier trained by cross-entropy, used by LearnedPOMDPModel._step instead of the
diffusion sampler, saved and loaded with the model."""
import pytest
import torch
from tensordict import TensorDict

from torchrl_voila.data import SpecCodec, collect_transitions, state_codecs
from torchrl_voila.envs import LearnedDiscreteObservationModel, LearnedPOMDPModel, make_model
from torchrl_voila.modules import Generator, ObservationClassifier, TransitionClassifier
from torchrl_voila.objectives import TransitionClassifierLoss
from torchrl_voila.trainers import TrainingConfig, train_voila
from torchrl_voila.trainers.config import stages_for, transition_model_for


@pytest.mark.parametrize("name, kwargs", [("tiger", {}), ("rocksample", {}), ("mars", {"n": 5, "m": 3}),
                                          ("navigation", {})])
def test_the_class_layout_round_trips_every_discrete_problems_dynamic_leaves(name, kwargs):
    model = make_model(name, **kwargs)
    codec = state_codecs(model).target
    state = model.initial_belief(64, generator=torch.Generator().manual_seed(0))["state"]
    classes = codec.encode_classes(state)
    layout = codec.class_layout()
    assert classes.shape == (64, len(layout.num_classes))
    assert bool((classes >= 0).all()) and bool((classes < torch.tensor(layout.num_classes)).all())
    # one-hot classes: exactly one feature per element, at its class
    one_hot = codec.encode_class_onehot(state)
    assert one_hot.shape == (64, sum(layout.num_classes))
    assert torch.equal(one_hot.gather(-1, classes + torch.tensor([0, *layout.num_classes[:-1]]).cumsum(0)),
                       torch.ones(classes.shape))
    assert torch.equal(one_hot.sum(-1), torch.full((64,), float(len(layout.num_classes))))
    back = codec.decode_classes(classes)
    for key in codec.keys:
        assert back.get(key).dtype == state.get(key).dtype
        assert torch.equal(back.get(key), state.get(key))


def test_auto_picks_the_head_only_where_every_dynamic_leaf_is_discrete():
    assert transition_model_for(make_model("rocksample"), TrainingConfig()) == "categorical"
    assert transition_model_for(make_model("mars", n=5, m=3), TrainingConfig()) == "categorical"  # bounded ints
    assert transition_model_for(make_model("floor_positioning"), TrainingConfig()) == "diffusion"
    # a continuous observation model keeps the diffusion stages (they would train f_Z)
    assert transition_model_for(make_model("rocksample"), TrainingConfig(observation_model="continuous")) == "diffusion"
    with pytest.raises(ValueError, match="position"):
        transition_model_for(make_model("floor_positioning"), TrainingConfig(transition_model="categorical"))
    assert stages_for(make_model("rocksample").observation_spec, "categorical") == ("transition", "likelihood")


# ---------------------------------------------------------------------------- a toy rare change
def _toy_rows(n, seed):
    """State: a counter ``c`` in 0..3 (one-hot) and 3 bits; actions 0..3. ``c' = (c + a) % 4``;
    bit 0 turns off when ``a == 3``, ``c == 3`` and every bit is on (0.8 % of uniform rows);
    the other bits never change."""
    g = torch.Generator().manual_seed(seed)
    c = torch.randint(4, (n,), generator=g)
    bits = torch.randint(2, (n, 3), generator=g)
    a = torch.randint(4, (n,), generator=g)
    return c, bits, a


def _toy_next(c, bits, a):
    nxt = bits.clone()
    rare = (a == 3) & (c == 3) & bits.bool().all(-1)
    nxt[rare, 0] = 0
    return torch.stack([(c + a) % 4], -1), nxt, rare


def _toy_encode(c, bits):
    return torch.cat([torch.nn.functional.one_hot(c, 4).float(), bits.float()], -1)


def _train_toy(change_share, steps=600, seed=0):
    torch.manual_seed(seed)
    c, bits, a = _toy_rows(20000, seed)
    c_next, bits_next, rare = _toy_next(c, bits, a)
    data = TensorDict({"state": _toy_encode(c, bits), "action": a,
                       "state_classes": torch.cat([c[:, None], bits], -1),
                       "transition_classes": torch.cat([c_next, bits_next], -1)}, [20000])
    net = TransitionClassifier(7, 4, num_classes=[4, 2, 2, 2], leaf_sizes=[1, 3], hidden_dim=64, num_layers=2)
    net.fit_normalization(data["state"]).fit_change_rates(data["state_classes"], data["transition_classes"])
    loss = TransitionClassifierLoss(net, change_share=change_share)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        batch = data[torch.randint(len(data), (256,), generator=g)]
        opt.zero_grad()
        loss(batch)["loss_transition"].backward()
        opt.step()
    return net.eval(), rare.float().mean()


def test_the_head_learns_a_rare_deterministic_change_exactly():
    net, rare_rate = _train_toy(change_share=0.05)
    assert 0.004 < float(rare_rate) < 0.012
    # the fitted rates: the counter's leaf changes in 3/4 of the rows, the bits' leaf in ~0.8 %
    assert abs(float(net.change_rate[0]) - 0.75) < 0.02 and abs(float(net.change_rate[1]) - float(rare_rate)) < 1e-6
    # every (state, action): 4 counters x 8 bit patterns x 4 actions, the rare ones among them
    c, bits, a = torch.meshgrid(torch.arange(4), torch.arange(8), torch.arange(4), indexing="ij")
    c, a = c.reshape(-1), a.reshape(-1)
    bits = (bits.reshape(-1, 1) >> torch.arange(3)) & 1
    c_next, bits_next, rare = _toy_next(c, bits, a)
    with torch.no_grad():
        predicted = net.sample(_toy_encode(c, bits), a, temperature=0.0)
    assert int(rare.sum()) == 1
    assert torch.equal(predicted, torch.cat([c_next, bits_next], -1))


def test_the_change_weight_leaves_the_rows_without_a_change_as_plain_cross_entropy():
    net = TransitionClassifier(7, 4, num_classes=[4, 2, 2, 2], leaf_sizes=[1, 3], hidden_dim=16)
    net.change_rate.copy_(torch.tensor([0.5, 0.01, 0.01, 0.01]))
    weighted, plain = TransitionClassifierLoss(net, change_share=0.05), TransitionClassifierLoss(net)
    assert weighted.change_weight().tolist() == pytest.approx([1.0, 5.0, 5.0, 5.0])
    c, bits, a = _toy_rows(64, seed=3)
    same = TensorDict({"state": _toy_encode(c, bits), "action": a, "state_classes": torch.cat([c[:, None], bits], -1),
                       "transition_classes": torch.cat([c[:, None], bits], -1)}, [64])
    assert torch.equal(weighted(same)["loss_transition"], plain(same)["loss_transition"])
    flipped = same.clone()
    flipped["transition_classes"][:, 1] = 1 - flipped["transition_classes"][:, 1]  # bit 0 changes in every row
    per_element = -torch.log_softmax(net(same["state"], a), -1).gather(
        -1, flipped["transition_classes"].unsqueeze(-1)).squeeze(-1)
    expected = (per_element * torch.tensor([1.0, 5.0, 1.0, 1.0])).sum(-1).mean()
    assert torch.allclose(weighted(flipped)["loss_transition"], expected)


def test_gumbel_draws_at_temperature_one_follow_the_softmax_and_zero_is_its_argmax():
    net = TransitionClassifier(3, 2, num_classes=[3, 2], hidden_dim=16)
    s, a = torch.randn(1, 3).expand(40000, 3), torch.zeros(40000, dtype=torch.long)
    with torch.no_grad():
        p = torch.softmax(net(s[:1], a[:1]), -1)[0]
        draws = net.sample(s, a, temperature=1.0, generator=torch.Generator().manual_seed(0))
        frequency = torch.stack([torch.bincount(draws[:, e], minlength=3).float() / 40000 for e in range(2)])
        assert torch.allclose(frequency[0], p[0], atol=0.01) and torch.allclose(frequency[1, :2], p[1, :2], atol=0.01)
        assert int(frequency[1, 2]) == 0  # the bit has no third class
        assert torch.equal(net.sample(s[:5], a[:5], temperature=0.0), net(s[:5], a[:5]).argmax(-1))


# ---------------------------------------------------------------------------- the model
def _mars_model(input_encoding="vector", **kwargs):
    task = make_model("mars", n=5, m=3)
    codecs = state_codecs(task)
    layout = codecs.target.class_layout()
    width = sum(codecs.input.class_layout().num_classes) if input_encoding == "classes" else codecs.input.dim
    head = TransitionClassifier(width, task.num_actions, layout.num_classes, layout.leaf_sizes,
                                hidden_dim=16, num_layers=1, input_encoding=input_encoding)
    classifier = ObservationClassifier(codecs.input.dim, task.num_actions, task.num_observation_keys,
                                       SpecCodec(task.observation_spec).dim, hidden_dim=16, num_layers=1)
    return LearnedDiscreteObservationModel(task, head, classifier, **kwargs)


@pytest.mark.parametrize("input_encoding", ["vector", "classes"])
def test_static_leaves_are_bitwise_unchanged_by_the_categorical_head(input_encoding):
    model = _mars_model(input_encoding, transition_temperature=1.0)
    assert model.categorical_transition
    td = model.initial_belief(256, generator=torch.Generator().manual_seed(0))
    td["action"] = torch.randint(model.num_actions, (256,), generator=torch.Generator().manual_seed(1))
    out = model.step(td, generator=torch.Generator().manual_seed(2))
    for key in ("rock_x", "rock_y"):
        assert torch.equal(out["next", "state", key], td["state", key])
    # the untrained head moves the agents at random, within the spec
    assert not torch.equal(out["next", "state", "agent_x"], td["state", "agent_x"])
    assert model.state_spec.is_in(out["next", "state"])


def test_a_head_of_another_layout_is_refused_naming_the_classes():
    task = make_model("rocksample")
    codecs = state_codecs(task)
    head = TransitionClassifier(codecs.input.dim, task.num_actions, [7, 7, 2], hidden_dim=8)
    classifier = ObservationClassifier(codecs.input.dim, task.num_actions, 3, 3, hidden_dim=8)
    with pytest.raises(ValueError, match="position, rocks, exited"):
        LearnedDiscreteObservationModel(task, head, classifier)
    floor = make_model("floor_positioning")
    with pytest.raises(ValueError, match="continuous dynamic leaves"):
        LearnedPOMDPModel(floor, TransitionClassifier(2, 9, [2, 2], hidden_dim=8), Generator(4, 2, 9, hidden_dim=8),
                          Generator(4, 2, 9, hidden_dim=8))


def test_tiger_trains_the_transition_stage_and_the_saved_model_loads_and_steps_alike(tmp_path):
    """End to end: `auto` picks the head for Tiger (one categorical leaf); it learns that
    LISTEN keeps the tiger and that opening a door puts it behind either door (p = 0.5)."""
    collect_transitions("tiger", 6000, tmp_path / "data", progress=False, verbose=False)
    config = TrainingConfig(transition_steps=300, likelihood_steps=20, batch_size=256, hidden_dim=32, num_layers=2,
                            learning_rate=3e-3, log_every=50, checkpoint_every=1000)
    summary = train_voila(tmp_path / "data", tmp_path / "run", config=config, progress=False, verbose=False,
                          logger="none")
    assert summary["transition_model"] == "categorical" and set(summary["stages"]) == {"transition", "likelihood"}
    model = LearnedPOMDPModel.load(tmp_path / "run" / "learned_model.pt")
    assert model.categorical_transition and isinstance(model.transition_generator, TransitionClassifier)
    assert model.transition_temperature == 1.0  # Tiger's resets are random
    assert float(model.transition_generator.change_rate[0]) > 0.1  # opening resets the tiger
    n = 4000
    td = TensorDict({"state": {"tiger": torch.arange(n) % 2}, "action": torch.zeros(n, dtype=torch.long)}, [n])
    listen = model.step(td.clone(), generator=torch.Generator().manual_seed(0))["next", "state", "tiger"]
    assert float((listen != td["state", "tiger"]).float().mean()) < 0.005, float((listen != td["state", "tiger"]).float().mean())
    td["action"] = torch.ones(n, dtype=torch.long)  # open a door: the tiger is reset at random
    opened = model.step(td.clone(), generator=torch.Generator().manual_seed(0))["next", "state", "tiger"]
    assert abs(float((opened != td["state", "tiger"]).float().mean()) - 0.5) < 0.05
    # save/load round trip: the same draws from the same generator, bit for bit
    model.save(tmp_path / "copy.pt")
    again = LearnedPOMDPModel.load(tmp_path / "copy.pt")
    again_opened = again.step(td.clone(), generator=torch.Generator().manual_seed(0))["next", "state", "tiger"]
    assert torch.equal(again_opened, opened)
    assert LearnedPOMDPModel.load(tmp_path / "copy.pt", transition_temperature=0.0).transition_temperature == 0.0


def test_a_file_with_a_generator_as_f_t_still_loads_as_a_diffusion_model(tmp_path):
    task = make_model("tiger")
    kwargs = {"transition_generator": dict(sample_dim=2, cond_dim=2, num_actions=3, hidden_dim=8),
              "likelihood": dict(state_dim=2, num_actions=3, num_keys=2, obs_dim=2, hidden_dim=8)}
    classifier = ObservationClassifier(**kwargs["likelihood"])
    model = LearnedDiscreteObservationModel(task, Generator(**kwargs["transition_generator"]), classifier,
                                            network_kwargs=kwargs, problem={"name": "tiger", "kwargs": {}})
    model.save(tmp_path / "old.pt")
    loaded = LearnedPOMDPModel.load(tmp_path / "old.pt")
    assert not loaded.categorical_transition and isinstance(loaded.transition_generator, Generator)
