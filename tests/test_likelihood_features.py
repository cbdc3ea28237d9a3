"""A problem's derived likelihood features (POMDPModel.likelihood_features, TrainingConfig.likelihood_features):
the planar ray cast, LeggedNavigation's view profile, the training rows and the saved model."""
import math

import pytest
import torch

from torchrl_voila.data import SpecCodec, load_transitions, state_codecs
from torchrl_voila.envs import LearnedPOMDPModel, make_model
from torchrl_voila.envs.mujoco.geometry import cast_rays
from torchrl_voila.envs.mujoco.legged_navigation import VIEW_CLASSES, VIEW_RAYS, LeggedNavigation, _WALL_RGBA
from torchrl_voila.modules import Generator, LikelihoodModel
from torchrl_voila.trainers.config import TrainingConfig, stage_config
from torchrl_voila.trainers.learning_set import transition_tuples
from torchrl_voila.trainers.training import _likelihood_state_inputs


def test_a_ray_cast_meets_the_nearest_face_at_its_hand_computed_distance():
    # a wall whose west face is x = 2, from y = -1 to 1; a second behind it (face x = 5); a box around (0, -5)
    rectangles = torch.tensor([[2.5, 0.0, 0.5, 1.0], [6.0, 0.0, 1.0, 8.0], [0.0, -5.0, 1.0, 1.0]])
    origins = torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, -5.0]])
    angles = torch.tensor([[0.0], [math.atan2(0.5, 2.0)], [math.atan2(2.0, 2.0)], [math.pi / 2], [1.0]])
    distance, index = cast_rays(origins, angles, rectangles)
    # straight ahead: the first wall's face at 2 m; 0.5 m to the left at x = 2: sqrt(4.25);
    # at 45 degrees the first wall is passed over (y = 2 > 1 at x = 2) and the second's face is at 5 * sqrt(2);
    # straight up meets nothing; an origin inside a box is at 0 from it
    assert index.reshape(-1).tolist() == [0, 0, 1, -1, 2]
    expected = torch.tensor([2.0, math.sqrt(4.25), 5 * math.sqrt(2), math.inf, 0.0])
    assert torch.allclose(distance.reshape(-1), expected, atol=1e-5)
    # per-row rectangles give the same as shared ones, and the blocks of rows change nothing
    many = torch.rand(3000, 2) * 4 - 2
    turns = torch.rand(3000, 5) * 6.28
    shared = cast_rays(many, turns, rectangles)
    per_row = cast_rays(many, turns, rectangles.expand(3000, -1, -1))
    assert torch.equal(shared[0], per_row[0]) and torch.equal(shared[1], per_row[1])
    none = cast_rays(origins, angles, rectangles[:0])
    assert torch.isinf(none[0]).all() and (none[1] == -1).all()
    empty = cast_rays(origins[:0], angles[:0], rectangles)  # no rows (a planner may weigh none)
    assert empty[0].shape == (0, 1) and empty[1].shape == (0, 1)


@pytest.fixture(scope="module")
def legged():
    return LeggedNavigation(wall_config=None, seed=0)


def _states(model, n, config, seed=0):
    state = model.initial_belief(n, generator=torch.Generator().manual_seed(seed))["state"]
    state["wall_config"] = torch.full((n,), config, dtype=torch.long)
    return state


def test_the_view_profile_sees_a_wall_straight_ahead_at_its_distance(legged):
    state = _states(legged, 1, 1)
    state["position"][:, :2] = torch.tensor([[-5.0, 5.0]])  # heading +x; wall A (config 1) covers y in [-4, 10]
    profile = legged.likelihood_features(state).reshape(VIEW_RAYS, len(VIEW_CLASSES))
    assert legged.likelihood_feature_dim == VIEW_RAYS * len(VIEW_CLASSES)
    wall = VIEW_CLASSES.index(_WALL_RGBA)
    camera_x = -5.0 + 0.42  # the camera sits 0.42 m ahead of the base's centre
    face = -3.0 - 0.15
    # the two middle rays are tan^-1(1/32) off the heading: 1 / distance = cos(angle) / (face - camera)
    angle = math.atan(1 / VIEW_RAYS)
    for ray in (VIEW_RAYS // 2 - 1, VIEW_RAYS // 2):
        assert profile[ray, wall].item() == pytest.approx(math.cos(angle) / (face - camera_x), rel=1e-5)
        assert (profile[ray].ne(0).sum()) == 1  # one slot per ray
    # in configuration 3 wall A spans y in [-10, 4]: at y = 5 the camera looks through its gap
    state["wall_config"] = torch.tensor([3])
    through = legged.likelihood_features(state).reshape(VIEW_RAYS, len(VIEW_CLASSES))
    assert through[VIEW_RAYS // 2, wall] < 1 / 5.5  # wall B (x = 2.85 face) or farther, not wall A at 1.43 m
    assert (through > 0).sum() == VIEW_RAYS  # every ray meets something in the walled scene


def test_the_view_profile_reads_only_the_pose_and_the_walls(legged):
    state = _states(legged, 64, 2, seed=1)
    state["position"][:, :2] = torch.rand(64, 2, generator=torch.Generator().manual_seed(2)) * 19 - 9.5
    before = legged.likelihood_features(state)
    moved = state.clone()
    moved["linear_velocity"] = torch.randn(64, 3) * 5
    moved["angular_velocity"] = torch.randn(64, 3) * 5
    moved["position"][:, 2] += 0.3  # height: the planar view does not read it
    assert torch.equal(legged.likelihood_features(moved), before)
    other = state.clone()
    other["wall_config"] = torch.full((64,), 5, dtype=torch.long)
    assert not torch.equal(legged.likelihood_features(other), before)
    # a batch of any shape: the same rows; none at all
    assert torch.equal(legged.likelihood_features(state.reshape(8, 8)).reshape(64, -1), before)
    assert legged.likelihood_features(state[:0]).shape == (0, legged.likelihood_feature_dim)


def _tiny_model(task, features: bool):
    codecs = state_codecs(task)
    obs_dim = SpecCodec(task.observation_spec).dim
    extra = task.likelihood_feature_dim if features else 0
    kwargs = {
        "transition_generator": dict(sample_dim=codecs.target.dim, cond_dim=codecs.input.dim, num_actions=task.num_actions,
                                     hidden_dim=8, num_layers=1),
        "observation_generator": dict(sample_dim=obs_dim, cond_dim=codecs.input.dim, num_actions=task.num_actions,
                                      hidden_dim=8, num_layers=1),
        "likelihood": dict(state_dim=codecs.input.dim + extra, num_actions=task.num_actions, obs_dim=obs_dim,
                           hidden_dim=8, num_layers=1, form="gaussian_shared",
                           state_features=list(range(9)) + list(range(codecs.input.dim, codecs.input.dim + extra))),
    }
    torch.manual_seed(0)
    return LearnedPOMDPModel(task, Generator(**kwargs["transition_generator"]),
                             Generator(**kwargs["observation_generator"]), LikelihoodModel(**kwargs["likelihood"]),
                             network_kwargs=kwargs, problem={"name": "legged_navigation", "kwargs": {}},
                             likelihood_features=features)


def test_a_model_whose_likelihood_reads_the_features_saves_and_loads(legged, tmp_path):
    model = _tiny_model(legged, True)
    states = _states(legged, 6, 3, seed=4)
    frames = legged.render_frames(states)
    action = torch.zeros(6, dtype=torch.long)
    scores = model.observation_log_prob(states, action, frames)
    # the likelihood's input is the encoding followed by the view profile: the walls move the score
    walls = states.clone()
    walls["wall_config"] = torch.full((6,), 4, dtype=torch.long)
    assert not torch.equal(model.observation_log_prob(walls, action, frames), scores)
    path = tmp_path / "learned_model.pt"
    model.save(path)
    loaded = LearnedPOMDPModel.load(path, legged)
    assert loaded.uses_likelihood_features
    assert torch.equal(loaded.observation_log_prob(states, action, frames), scores)
    # the filter's grouped weights (row b: particles 3b..3b+2 against frame 3b) read the same input
    grouped = loaded._grouped_log_prob(states.reshape(2, 3), action[:2], frames[::3])
    assert torch.allclose(grouped[:, 0], scores[::3], atol=1e-4)
    # a model without the features writes no entry (older files read as before) and loads without them
    plain = _tiny_model(legged, False)
    assert "likelihood_features" not in plain.state_dict()
    plain.save(tmp_path / "plain.pt")
    assert not LearnedPOMDPModel.load(tmp_path / "plain.pt", legged).uses_likelihood_features
    with pytest.raises(ValueError, match="declares no likelihood features"):
        LearnedPOMDPModel(make_model("floor_positioning"), Generator(2, 2, 9, hidden_dim=8, num_layers=1),
                          Generator(4, 2, 9, hidden_dim=8, num_layers=1), LikelihoodModel(2, 9, 4, hidden_dim=8),
                          likelihood_features=True)


def test_the_likelihood_rows_carry_the_features_after_the_encoding(floor_data_dir):
    task = make_model("floor_positioning")
    codecs = state_codecs(task)
    raw = load_transitions(floor_data_dir).storage[:]

    def features(state):  # a stand-in for a problem's: the distance of the position from the origin
        return state["position"].norm(dim=-1, keepdim=True)

    plain = transition_tuples(raw, codecs.input, SpecCodec(task.observation_spec), codecs.target, residual=True)[:5]
    extended = transition_tuples(raw, codecs.input, SpecCodec(task.observation_spec), codecs.target, residual=True,
                                 next_state_features=features)[:5]
    assert torch.equal(extended["next_state"][:, : codecs.input.dim], plain["next_state"])
    assert torch.allclose(extended["next_state"][:, -1], raw[:5]["next", "state", "position"].norm(dim=-1))
    assert torch.equal(extended["state"], plain["state"])  # f_T's and f_Z's inputs are unchanged
    # the selection reads the chosen leaves' features and then every derived one
    selected, classes = _likelihood_state_inputs(codecs.input, ("position",), feature_dim=3)
    assert selected == list(range(codecs.input.dim)) + [codecs.input.dim, codecs.input.dim + 1, codecs.input.dim + 2]
    assert classes == []


def test_the_option_is_recorded_only_when_on_and_refuses_local_negatives():
    off, _ = stage_config(TrainingConfig(), "likelihood")
    on, _ = stage_config(TrainingConfig(likelihood_features=True), "likelihood")
    assert "likelihood_features" not in off and on["likelihood_features"] is True
    with pytest.raises(ValueError, match="likelihood_local_negatives"):
        TrainingConfig(likelihood_features=True, likelihood_local_negatives=4).validate()
    with pytest.raises(ValueError, match="True or False"):
        TrainingConfig(likelihood_features="yes").validate()
