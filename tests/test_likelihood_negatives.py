"""Local likelihood negatives (objectives.PoseShift, ContrastiveLikelihoodLoss(local_negatives=)) and the
gaussian likelihood form (LikelihoodModel(form="gaussian"), nll_weight)."""
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Composite, Unbounded

from torchrl_voila.data.codec import SpecCodec
from torchrl_voila.envs.mujoco.geometry import yaw_from_6d, yaw_to_6d
from torchrl_voila.modules import LikelihoodModel
from torchrl_voila.objectives import ContrastiveLikelihoodLoss
from torchrl_voila.objectives.likelihood_negatives import PoseShift
from torchrl_voila.trainers.config import TrainingConfig, stage_config

ROBOT = Composite(position=Unbounded(shape=(3,)), orientation=Unbounded(shape=(6,)), velocity=Unbounded(shape=(3,)))


def _robot_states(n, gen):
    yaw = torch.rand(n, generator=gen) * 2 * math.pi - math.pi
    position = torch.cat([torch.rand(n, 2, generator=gen) * 10, torch.full((n, 1), 0.35)], -1)
    velocity = torch.randn(n, 3, generator=gen)
    return torch.cat([position, yaw_to_6d(yaw), velocity], -1), yaw


def test_pose_shift_moves_only_the_planar_pose_and_keeps_a_rotation():
    gen = torch.Generator().manual_seed(0)
    state, yaw = _robot_states(50, gen)
    copies = PoseShift(SpecCodec(ROBOT), count=40, shift=0.5, turn=0.3)(state, gen)
    assert copies.shape == (50, 40, 12)
    assert torch.equal(copies[..., 2], state[:, None, 2].expand(50, 40))  # height kept bitwise
    assert torch.equal(copies[..., 9:], state[:, None, 9:].expand(50, 40, 3))  # velocity kept bitwise
    first, second = copies[..., 3:6], copies[..., 6:9]
    assert torch.allclose(first.norm(dim=-1), torch.ones(50, 40), atol=1e-5)
    assert torch.allclose(second.norm(dim=-1), torch.ones(50, 40), atol=1e-5)
    assert (first * second).sum(-1).abs().max() < 1e-5  # the columns stay orthogonal
    assert torch.allclose(first[..., 2], torch.zeros(50, 40)) and torch.allclose(second[..., 2], torch.zeros(50, 40))
    turn = torch.remainder(yaw_from_6d(copies[..., 3:9]) - yaw[:, None] + math.pi, 2 * math.pi) - math.pi
    shift = copies[..., :2] - state[:, None, :2]
    # each copy's offset is a difference of two draws: sqrt(2) times the draw's scale
    assert shift.std().item() == pytest.approx(math.sqrt(2) * 0.5, rel=0.1)
    assert turn.std().item() == pytest.approx(math.sqrt(2) * 0.3, rel=0.1)


def test_pose_shift_does_not_centre_the_copies_on_the_true_state():
    # s'_m = s' + g_m - g_0: the copies of one state share -g_0, so s' is one draw among them,
    # not their centre (what makes the local softmax's optimum the posterior; docs/voila.md)
    gen = torch.Generator().manual_seed(3)
    state, _ = _robot_states(200, gen)
    shift = PoseShift(SpecCodec(ROBOT), count=500, shift=1.0, turn=0.0)(state, gen)[..., :2] - state[:, None, :2]
    centre = shift.mean(1)  # [200, 2], about -g_0 of each state
    assert centre.std().item() == pytest.approx(1.0, rel=0.15)  # a centred cloud would give 1 / sqrt(500)


def test_pose_shift_needs_a_position_and_a_6d_orientation():
    with pytest.raises(ValueError, match="'position'"):
        PoseShift(SpecCodec(Composite(speed=Unbounded(shape=(2,)))), count=2, shift=0.5)
    with pytest.raises(ValueError, match="6D orientation"):
        PoseShift(SpecCodec(Composite(position=Unbounded(shape=(2,)), orientation=Unbounded(shape=(4,)))), count=2,
                  shift=0.5)
    with pytest.raises(ValueError, match="count"):
        PoseShift(SpecCodec(ROBOT), count=0, shift=0.5)


def _room(n, gen):
    """A position in [0, 10]^3 read by a sharp sensor (sd 0.05 per axis): in a batch of 32 the
    nearest other state is about 2 away, so in-batch negatives never test the sensor's resolution."""
    state = torch.rand(n, 3, generator=gen) * 10
    return state, state + 0.05 * torch.randn(n, 3, generator=gen)


def _train(loss, model, steps, gen, batch=32):
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(steps):
        state, observation = _room(batch, gen)
        td = TensorDict({"next_state": state, "action": torch.zeros(batch, dtype=torch.long), "observation": observation},
                        [batch])
        optimizer.zero_grad()
        loss(td)["loss_likelihood"].backward()
        optimizer.step()


def _true_above_displaced(model, gen, offset=0.15, n=400, draw=None):
    """How often ``l(s, o) > l(s + offset along a random one of the first 3 axes, o)`` for fresh
    draws of ``draw(n, gen) -> (state, observation)`` (default :func:`_room`)."""
    state, observation = (draw or _room)(n, gen)
    displaced = state.clone()
    axis = torch.randint(3, (n,), generator=gen)
    displaced[torch.arange(n), axis] += offset * torch.sign(torch.rand(n, generator=gen) - 0.5)
    action = torch.zeros(n, dtype=torch.long)
    with torch.no_grad():
        return (model(state, action, observation) > model(displaced, action, observation)).float().mean().item()


def _shift_position(state, gen):  # 16 copies moved by differences of N(0, 0.1^2) draws
    draws = torch.randn(state.shape[0], 17, state.shape[1], generator=gen) * 0.1
    return state.unsqueeze(1) + (draws[:, 1:] - draws[:, :1])


def test_local_negatives_rank_the_true_state_above_a_nearby_one():
    torch.manual_seed(0)
    scores = {}
    for name, local in (("in-batch", None), ("local", _shift_position)):
        model = LikelihoodModel(3, 1, 3, hidden_dim=32, num_layers=2, fourier_features=8, fourier_scale=1.0)
        model.fit_normalization(*_room(2000, torch.Generator().manual_seed(1)))
        loss = ContrastiveLikelihoodLoss(model, local_negatives=local, generator=torch.Generator().manual_seed(2))
        _train(loss, model, 1000, torch.Generator().manual_seed(3))
        scores[name] = _true_above_displaced(model, torch.Generator().manual_seed(4))
    # 0.15 is 3 sensor sds: the exact likelihood ranks the true state first in 93 % of draws
    # (measured here: in-batch 0.66, local 0.76)
    assert scores["local"] > 0.7, scores
    assert scores["local"] > scores["in-batch"] + 0.05, scores


def test_local_term_reports_its_accuracy_and_checks_the_copies_shape():
    model = LikelihoodModel(3, 1, 3, hidden_dim=8, num_layers=1)
    state, observation = _room(8, torch.Generator().manual_seed(0))
    td = TensorDict({"next_state": state, "action": torch.zeros(8, dtype=torch.long), "observation": observation}, [8])
    out = ContrastiveLikelihoodLoss(model, local_negatives=_shift_position, generator=torch.Generator())(td)
    assert 0.0 <= out["likelihood_local_accuracy"].item() <= 1.0
    bad = ContrastiveLikelihoodLoss(model, local_negatives=lambda s, gen: s, generator=torch.Generator())
    with pytest.raises(Exception, match=r"\[N, K, 3\]"):
        bad(td)


@pytest.mark.parametrize("form", ["gaussian", "gaussian_shared"])
def test_gaussian_form_learns_the_sensor_by_maximum_likelihood(form):
    torch.manual_seed(0)
    model = LikelihoodModel(3, 1, 3, hidden_dim=32, num_layers=2, form=form)
    model.fit_normalization(*_room(2000, torch.Generator().manual_seed(1)))
    loss = ContrastiveLikelihoodLoss(model, nll_weight=1.0)
    # a shared log-scale is one parameter per feature: Adam moves it by about lr per step, and
    # the sensor's 0.05 is log-scale -4 in standardised units, so that form needs more steps
    _train(loss, model, 600 if form == "gaussian" else 2000, torch.Generator().manual_seed(3), batch=64)
    state = torch.tensor([[2.0, 5.0, 5.0], [2.1, 5.0, 5.0], [7.0, 5.0, 5.0]])
    observation = torch.tensor([[2.0, 5.0, 5.0]])
    with torch.no_grad():
        logits = model.pairwise_logits(state, torch.zeros(3, dtype=torch.long), observation).squeeze(-1)
    # the exact log-ratio between x = 2.0 and 2.1 for o = 2.0 is 0.1^2 / (2 * 0.05^2) = 2 nats
    assert logits[0] - logits[1] == pytest.approx(2.0, abs=1.0)
    assert logits[0] - logits[2] > 50
    assert _true_above_displaced(model, torch.Generator().manual_seed(4)) > 0.85


def test_nll_needs_a_normalised_likelihood():
    with pytest.raises(ValueError, match="gaussian"):
        ContrastiveLikelihoodLoss(LikelihoodModel(3, 1, 3, hidden_dim=8), nll_weight=1.0)
    with pytest.raises(ValueError, match="likelihood_nll_weight"):
        TrainingConfig(likelihood_nll_weight=1.0).validate()
    with pytest.raises(ValueError, match="form"):
        LikelihoodModel(3, 1, 3, form="cosine")


def test_new_likelihood_options_leave_older_checkpoints_valid():
    # defaults add nothing to the likelihood's provenance, so runs trained before these options resume
    fields, digest = stage_config(TrainingConfig(), "likelihood")
    assert not any(name.startswith(("likelihood_local", "likelihood_form", "likelihood_nll")) for name in fields)
    on, on_digest = stage_config(TrainingConfig(likelihood_local_negatives=8, likelihood_form="gaussian"), "likelihood")
    assert on["likelihood_local_negatives"] == 8 and on["likelihood_form"] == "gaussian" and on_digest != digest
