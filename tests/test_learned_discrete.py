"""The categorical observation model of problems with discrete observations (issue 17 item 1):
an ObservationClassifier that samples and weighs the task's observation ids, so that VOPP
branches on them exactly with a learned model."""
import pytest
import torch
from tensordict import TensorDict

from torchrl_voila.data import SpecCodec, state_codecs
from torchrl_voila.envs import LearnedDiscreteObservationModel, LearnedPOMDPModel, make_model
from torchrl_voila.io import CheckpointError
from torchrl_voila.modules import Generator, ObservationClassifier
from torchrl_voila.objectives import ObservationClassifierLoss
from torchrl_voila.planners.vopp import plan
from torchrl_voila.trainers import TrainingConfig
from torchrl_voila.trainers.config import build_networks, observation_keys_for

LISTEN = 0


def _transitions(model, n, seed):
    """(s, a, s', o) of ``n`` random-policy steps of the exact model, from its initial belief."""
    g = torch.Generator().manual_seed(seed)
    td = model.initial_belief(n, generator=g)
    action = torch.randint(model.num_actions, (n,), generator=g)
    out = model.step(td.set("action", action), generator=g)
    return td["state"], action, out["next", "state"], out["next", "observation"]


@pytest.mark.parametrize("name", ["tiger", "rocksample", "mars", "navigation"])
def test_every_observation_id_survives_the_observation_codec(name):
    """The vocabulary stores encoded observations: decoding one must give back an observation
    with the same id, or a sampled id would emit a different observation."""
    model = make_model(name)
    _, _, _, observation = _transitions(model, 300, seed=1)
    codec = SpecCodec(model.observation_spec)
    decoded = codec.decode(codec.encode(observation))
    assert torch.equal(model.observation_key(decoded), model.observation_key(observation))


def _tiger_classifier(steps=300, seed=0):
    """An ObservationClassifier trained on exact Tiger transitions, with its vocabulary."""
    torch.manual_seed(seed)
    task = make_model("tiger")
    codec = state_codecs(task).input
    obs_codec = SpecCodec(task.observation_spec)
    n = 16384
    _, action, next_state, observation = _transitions(task, n, seed)
    data = TensorDict({"next_state": codec.encode(next_state), "action": action,
                       "observation_key": task.observation_key(observation)}, [n])
    net = ObservationClassifier(codec.dim, task.num_actions, task.num_observation_keys, obs_codec.dim, hidden_dim=32,
                                num_layers=2)
    net.fit_normalization(data["next_state"])
    net.set_vocabulary(data["observation_key"], obs_codec.encode(observation))
    loss = ObservationClassifierLoss(net)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        batch = data[torch.randint(n, (256,), generator=g)]
        opt.zero_grad()
        loss(batch)["loss_observation"].backward()
        opt.step()
    return task, codec, net.eval(), data


def test_the_classifier_learns_tigers_listening_accuracy_and_weighs_like_the_exact_model():
    task, codec, net, data = _tiger_classifier()
    tiger = TensorDict({"tiger": torch.tensor([0, 1])}, [2])
    # the maximum-likelihood optimum is the data's own frequency of "heard left" per (s', a)
    listened = data["action"] == LISTEN
    right = data["next_state"][:, 1] > 0.5  # one-hot tiger: column 1 is "right"
    empirical = [float((data["observation_key"][listened & side] == 0).float().mean()) for side in (~right, right)]
    with torch.no_grad():
        p_left = net.log_prob(codec.encode(tiger), torch.tensor([LISTEN, LISTEN]), torch.tensor([0, 0])).exp()
        # after opening a door the growl is a coin flip, whatever the tiger
        p_open = net.log_prob(codec.encode(tiger), torch.tensor([1, 1]), torch.tensor([0, 0])).exp()
    assert abs(float(p_left[0]) - empirical[0]) < 0.025 and abs(float(p_left[1]) - empirical[1]) < 0.025
    # ~2,700 listens per side: the data's frequencies are within 0.02 of the sensor's (3 s.e.)
    assert abs(float(p_left[0]) - task.listen_accuracy) < 0.04
    assert abs(float(p_left[1]) - (1 - task.listen_accuracy)) < 0.04
    assert torch.allclose(p_open, torch.full((2,), 0.5), atol=0.05)
    # the model's likelihood is that probability (normalised, exponent 1 by default)
    model = LearnedDiscreteObservationModel(task, Generator(codec.dim, codec.dim, 3, hidden_dim=8), net)
    log_p = model.observation_log_prob(tiger, torch.tensor([LISTEN, LISTEN]), torch.tensor([0, 0]))
    assert torch.allclose(log_p.exp(), p_left, atol=1e-6)
    # the filter's grouped weights equal the row-wise ones
    grouped = model._grouped_log_prob(tiger.reshape(1, 2), torch.tensor([LISTEN]), torch.tensor([0]))
    assert torch.allclose(grouped.reshape(2), log_p, atol=1e-5)


def _untrained_model(name="tiger", seed=0):
    task = make_model(name)
    codecs = state_codecs(task)
    obs_codec = SpecCodec(task.observation_spec)
    nets = build_networks(codecs.input.dim, obs_codec.dim, task.num_actions,
                          TrainingConfig(hidden_dim=16, num_layers=1, sampler_fourier_features=0,
                                         likelihood_fourier_features=0),
                          transition_dim=codecs.target.dim, num_observation_keys=task.num_observation_keys)
    _, _, _, observation = _transitions(task, 2000, seed)
    nets["likelihood"][0].set_vocabulary(task.observation_key(observation), obs_codec.encode(observation))
    return LearnedDiscreteObservationModel(
        task, nets["transition_generator"][0], nets["likelihood"][0],
        network_kwargs={name: kwargs for name, (_, kwargs) in nets.items()}, problem={"name": name, "kwargs": {}})


@pytest.mark.parametrize("name", ["tiger", "rocksample"])
def test_vopp_branches_exactly_on_the_learned_models_observation_ids(name):
    model = _untrained_model(name)
    assert model.has_discrete_observations and model.num_observation_keys == make_model(name).num_observation_keys
    _, _, tree = plan(model, model.initial_belief(200), num_iterations=3, num_simulations=200, return_tree=True)
    assert not tree.widening and tree.observation_base == model.num_observation_keys
    # every child's key is its parent edge's times K plus the id its simulations observed
    depth1 = (tree.node_depth[: tree.num_nodes] == 1).nonzero().squeeze(1)
    assert depth1.numel() >= 2
    # at most one child per (edge, id): no widening duplicates
    edges = tree.node_parent_edge[depth1]
    per_edge = torch.bincount(edges)
    assert int(per_edge.max()) <= model.num_observation_keys
    # sampled observations are ids the data contained, and their key is the task's
    td = model.initial_belief(500).set("action", torch.zeros(500, dtype=torch.long))
    key = model.observation_key(model.step(td)["next", "observation"])
    assert bool(model.observation_classifier.seen[key].all())


def test_a_discrete_model_saves_and_loads_as_itself(tmp_path):
    model = _untrained_model("tiger")
    path = tmp_path / "model.pt"
    model.save(path)
    loaded = LearnedPOMDPModel.load(path)
    assert type(loaded) is LearnedDiscreteObservationModel and loaded.likelihood_exponent == 1.0
    assert torch.equal(loaded.observation_classifier.vocabulary, model.observation_classifier.vocabulary)
    assert torch.equal(loaded.observation_classifier.seen, model.observation_classifier.seen)
    state = TensorDict({"tiger": torch.tensor([0, 1, 1])}, [3])
    action, observation = torch.tensor([0, 0, 2]), torch.tensor([1, 0, 1])
    assert torch.equal(loaded.observation_log_prob(state, action, observation),
                       model.observation_log_prob(state, action, observation))
    # one classifier on disk: no observation generator is saved twice
    from torchrl_voila.io.fileformat import read_checkpoint

    saved, _ = read_checkpoint(path, kind="learned_model")
    assert sorted(saved["networks"]) == ["likelihood", "transition_generator"]
    # a file that says categorical but holds no classifier is refused, naming what is missing
    del saved["networks"]["likelihood"]
    from torchrl_voila.io.fileformat import save_checkpoint

    save_checkpoint(tmp_path / "broken.pt", saved, kind="learned_model")
    with pytest.raises(CheckpointError, match="likelihood"):
        LearnedPOMDPModel.load(tmp_path / "broken.pt")


def test_bad_discrete_model_inputs_are_named():
    task = make_model("tiger")
    codec = state_codecs(task).input
    generator = Generator(codec.dim, codec.dim, 3, hidden_dim=8)
    with pytest.raises(TypeError, match="ObservationClassifier"):
        LearnedDiscreteObservationModel(task, generator, generator)
    with pytest.raises(ValueError, match="3 ids, but Tiger has 2"):
        LearnedDiscreteObservationModel(task, generator, ObservationClassifier(codec.dim, 3, 3, 1, hidden_dim=8))
    fp = make_model("floor_positioning")
    with pytest.raises(ValueError, match="does not name its observations by ids"):
        LearnedDiscreteObservationModel(fp, generator, ObservationClassifier(2, 9, 2, 4, hidden_dim=8))
    with pytest.raises(ValueError, match="observation_model='categorical' needs"):
        observation_keys_for(fp, TrainingConfig(observation_model="categorical"))
    with pytest.raises(ValueError, match="observation_model must be one of"):
        TrainingConfig(observation_model="gaussian").validate()
    with pytest.raises(ValueError, match=r"ids must lie in \[0, 2\)"):
        ObservationClassifier(codec.dim, 3, 2, 1).set_vocabulary(torch.tensor([2]), torch.zeros(1, 1))
