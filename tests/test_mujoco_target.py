"""TargetFinding on MuJoCo: lidar, rewards, start distribution, errors, env."""
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_voila.envs import POMDPInputError, make
from torchrl_voila.envs.mujoco import TargetFinding
from torchrl_voila.envs.mujoco.geometry import yaw_to_6d
from torchrl_voila.envs.mujoco.target_finding import BOX_HALF, BOX_REGIONS, ROOM, TARGET_OFFSET

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def model():
    return TargetFinding(seed=0, num_threads=1)


def placed(model, xy, yaw, boxes=((3.5, 1.0), (3.5, 2.6)), target=(4.0, 1.0)):
    xy = torch.tensor(xy, dtype=torch.float32).reshape(-1, 2)
    n = xy.shape[0]
    state = model.robot.initial_state(xy, torch.as_tensor(yaw, dtype=torch.float32).expand(n).clone())
    state["box_positions"] = torch.tensor(boxes, dtype=torch.float32).expand(n, 2, 2).clone()
    state["target_position"] = torch.tensor(target, dtype=torch.float32).expand(n, 2).clone()
    return TensorDict(state, batch_size=[n])


def test_lidar_ranges_match_hand_computed_wall_distances(model):
    # At (1, 1.8) facing +x: east wall 3.9 m ahead, north 1.8, west 1.0, south 1.8 (rays
    # every 10 degrees counter-clockwise from the heading, so rays 0, 9, 18, 27).
    state = placed(model, [(1.0, 1.8)], 0.0)
    ranges = model.lidar_ranges(state)[0]
    assert ranges.shape == (36,)
    assert torch.allclose(ranges[[0, 9, 18, 27]], torch.tensor([ROOM[0] - 1.0, ROOM[1] - 1.8, 1.0, 1.8]), atol=1e-4)
    # Facing the box at (3.5, 1.0) from (1, 1.0): its west face at 3.25.
    facing_box = placed(model, [(1.0, 1.0)], 0.0)
    assert float(model.lidar_ranges(facing_box)[0, 0]) == pytest.approx(3.5 - BOX_HALF[0] - 1.0, abs=1e-4)
    # Turned by 90 degrees, ray 0 reads what ray 9 read.
    turned = placed(model, [(1.0, 1.8)], math.pi / 2)
    assert float(model.lidar_ranges(turned)[0, 0]) == pytest.approx(ROOM[1] - 1.8, abs=1e-4)


def test_target_is_seen_by_the_rays_but_hidden_behind_its_box(model):
    # From the east side of the room looking west, the target stands in front of box 0.
    state = placed(model, [(4.6, 1.0)], math.pi)
    assert float(model.lidar_ranges(state)[0, 0]) == pytest.approx(4.6 - 4.0 - 0.1, abs=1e-3)
    # From the west it is behind the box: the ray stops at the box's west face.
    state = placed(model, [(1.0, 1.0)], 0.0)
    assert float(model.lidar_ranges(state)[0, 0]) == pytest.approx(2.25, abs=1e-3)


def test_rewards_on_hand_placed_states(model):
    states = placed(model, [(4.0, 1.4), (3.5 - BOX_HALF[0] - 0.2, 1.0), (1.0, 1.8), (0.2, 1.8)], 0.0)
    reward, terminated = model.reward_and_termination(states, torch.zeros(4, dtype=torch.long), states)
    assert reward.tolist() == [100.0, -500.0, -1.0, -500.0]  # reached, box, free, west wall
    assert terminated.tolist() == [True, True, False, True]
    assert model.is_success(states).tolist() == [True, False, False, False]


def test_start_distribution(model):
    belief = model.initial_belief(500, generator=torch.Generator().manual_seed(0))["state"]
    boxes, target = belief["box_positions"], belief["target_position"]
    for index, (x_lo, x_hi, y_lo, y_hi) in enumerate(BOX_REGIONS):
        assert ((boxes[:, index, 0] >= x_lo) & (boxes[:, index, 0] <= x_hi)).all()
        assert ((boxes[:, index, 1] >= y_lo) & (boxes[:, index, 1] <= y_hi)).all()
    behind = (target.unsqueeze(1) - boxes - torch.tensor([TARGET_OFFSET, 0.0])).norm(dim=-1) < 1e-5  # [N, 2]
    assert (behind.sum(-1) == 1).all()
    assert 0.4 < behind[:, 0].float().mean() < 0.6  # either box, evenly
    reward, terminated = model.reward_and_termination(belief, torch.zeros(500, dtype=torch.long), belief)
    assert not terminated.any()  # no start touches anything


def test_batched_steps_are_deterministic(model):
    belief = model.initial_belief(6, generator=torch.Generator().manual_seed(2))["state"]
    td = TensorDict({"state": belief, "action": torch.arange(6)}, batch_size=[6])
    a = model.step(td.clone(), generator=torch.Generator().manual_seed(1))["next"]
    b = model.step(td.clone(), generator=torch.Generator().manual_seed(1))["next"]
    assert (a == b).all()
    log_p = model.observation_log_prob(a["state"], td["action"], a["observation"])
    shifted = a["state"].clone()
    shifted["position"][:, 0] += 0.2
    assert (log_p > model.observation_log_prob(shifted, td["action"], a["observation"])).all()


def test_bad_states_give_clear_errors(model):
    state = placed(model, [(1.0, 1.8)], 0.0)
    td = TensorDict({"state": state, "action": torch.zeros(1, dtype=torch.long)}, batch_size=[1])
    bad = td.clone()
    bad["state", "box_positions"][0, 0, 0] = math.inf
    with pytest.raises(POMDPInputError, match="box_positions"):
        model.step(bad)
    bad = td.clone()
    bad["state", "position"][0, 1] = -1.0
    with pytest.raises(POMDPInputError, match="outside the world"):
        model.step(bad)
    with pytest.raises(ValueError, match="start_region"):
        TargetFinding(start_region=(0.0, 9.0, 0.0, 1.0))


def test_env_specs_and_rollout():
    env = make("target_finding", batch_size=[3], seed=0, expose_state=True, num_threads=0)
    check_env_specs(env)
    td = env.rollout(10, break_when_any_done=False)
    assert td["next", "observation"].shape == (3, 10, 36)
    assert ((td["next", "observation"] >= 0) & (td["next", "observation"] <= 6.5)).all()
    state = env.true_state
    assert state["orientation"].shape == (3, 6)
    assert torch.allclose(state["orientation"][:, :3].norm(dim=-1), torch.ones(3))
    assert torch.allclose(yaw_to_6d(torch.atan2(state["orientation"][:, 1], state["orientation"][:, 0])),
                          state["orientation"], atol=1e-5)


def test_the_learned_likelihood_reads_what_the_lidar_sees(model):
    from torchrl_voila.data.codec import state_codecs
    from torchrl_voila.trainers.training import _likelihood_state_inputs

    leaves = set(model.state_spec.keys(include_nested=True, leaves_only=True))
    assert set(TargetFinding.likelihood_state_keys) == {"position", "orientation", "box_positions", "target_position"}
    assert set(TargetFinding.likelihood_state_keys) <= leaves
    assert {"linear_velocity", "angular_velocity"} <= leaves - set(TargetFinding.likelihood_state_keys)
    # the training code resolves them to the pose's 3 + 6, the boxes' 4 and the target's 2 features of the
    # 21 (velocities 9..14 left out), all read as numbers (no bounded id among them)
    features, classes = _likelihood_state_inputs(state_codecs(model).input, TargetFinding.likelihood_state_keys)
    assert features == [*range(9), *range(15, 21)] and classes == []


def test_training_defaults_validate_and_fill_only_the_unset_fields():
    from torchrl_voila.trainers.config import TrainingConfig, with_problem_defaults

    declared = TargetFinding.training_defaults
    out = with_problem_defaults(TrainingConfig().validate(), TargetFinding)
    assert {name: getattr(out, name) for name in declared} == declared
    assert (out.likelihood_form, out.likelihood_contrastive_weight, out.likelihood_cluster_size) == ("gaussian_shared", 0.0, 1)
    # a field the caller set keeps its value; the package's defaults with problem_defaults=False
    kept = with_problem_defaults(TrainingConfig(likelihood_steps=50).validate(), TargetFinding)
    assert (kept.likelihood_steps, kept.likelihood_form) == (50, "gaussian_shared")
    assert with_problem_defaults(TrainingConfig(problem_defaults=False), TargetFinding).likelihood_form == "joint"


def test_leaf_value_drives_the_route_to_the_states_target(model):
    """The leaf is the return of driving around the boxes to the state's own target: near +100 by
    it, higher beside the box than in front of it (the route's way round), lower facing away,
    the side of the target the state holds is the one it heads for, and a footprint 3 cm from a
    box loses most of the clearance penalty."""
    value = lambda xy, yaw=0.0, **kw: model.leaf_value(placed(model, xy, yaw, **kw))  # noqa: E731
    assert 88 < float(value([(4.3, 1.5)])) <= 100
    front, beside = value([(2.6, 1.0), (3.0, 1.9)])  # the same straight distance to (4.0, 1.0) within 5 cm
    assert float(beside) > float(front) + 3
    assert float(value([(2.0, 1.8)])) > float(value([(2.0, 1.8)], math.pi)) + 5
    lower, upper = (float(value([(2.6, 2.9)], target=target)) for target in ((4.0, 1.0), (4.0, 2.6)))
    assert upper > lower + 5  # by box 1, the target behind it is the nearer
    room, hugging = (float(v) for v in value([(2.8, 1.0), (2.97, 1.0)]))  # 0.2 m and 0.03 m from box 0
    assert room - hugging > 0.7 * model.leaf_clearance_penalty
