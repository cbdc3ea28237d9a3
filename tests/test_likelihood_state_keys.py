"""The likelihood's state selection (LikelihoodModel(state_features=), TrainingConfig.likelihood_state_keys,
POMDPModel.likelihood_state_keys) and maximum likelihood alone (likelihood_contrastive_weight=0)."""
import json

import pytest
import torch
from tensordict import TensorDict

from torchrl_voila.envs import LearnedPOMDPModel
from torchrl_voila.envs.problems.floor_positioning import FloorPositioning
from torchrl_voila.modules import LikelihoodModel
from torchrl_voila.objectives import ContrastiveLikelihoodLoss
from torchrl_voila.trainers.config import TrainingConfig, stage_config, with_problem_defaults
from torchrl_voila.trainers.training import train_voila

from test_likelihood_negatives import _true_above_displaced


def _world(n, gen):
    """A position in [0, 10]^3 seen by a sharp sensor (sd 0.05 per axis) beside three velocity-like
    features of sd 3 that the sensor does not see: state ``[n, 6]``, observation ``[n, 3]``."""
    position = torch.rand(n, 3, generator=gen) * 10
    nuisance = 3.0 * torch.randn(n, 3, generator=gen)
    return torch.cat([position, nuisance], -1), position + 0.05 * torch.randn(n, 3, generator=gen)


def _fit(model, steps, contrastive_weight=0.0, nll_weight=1.0):
    model.fit_normalization(*_world(2000, torch.Generator().manual_seed(1)))
    loss = ContrastiveLikelihoodLoss(model, nll_weight=nll_weight, contrastive_weight=contrastive_weight)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(3)
    for _ in range(steps):
        state, observation = _world(64, gen)
        td = TensorDict({"next_state": state, "action": torch.zeros(64, dtype=torch.long),
                         "observation": observation}, [64])
        optimizer.zero_grad()
        loss(td)["loss_likelihood"].backward()
        optimizer.step()
    return model


def test_a_selected_likelihood_learns_the_sensor_and_ignores_the_rest():
    torch.manual_seed(0)
    model = _fit(LikelihoodModel(6, 1, 3, hidden_dim=32, num_layers=2, form="gaussian_shared",
                                 state_features=[0, 1, 2]), 2000)
    # 0.15 is 3 sensor sds: the exact likelihood ranks the true state first in 93 % of draws
    # (measured: 0.88; the same network reading all six features: 0.877)
    assert _true_above_displaced(model, torch.Generator().manual_seed(4), draw=_world) > 0.85
    state, observation = _world(50, torch.Generator().manual_seed(5))
    moved = state.clone()
    moved[:, 3:] = 100.0 * torch.randn(50, 3)  # far outside anything seen
    action = torch.zeros(50, dtype=torch.long)
    with torch.no_grad():
        assert torch.equal(model(state, action, observation), model(moved, action, observation))
        assert torch.equal(model.pairwise_logits(state, action, observation),
                           model.pairwise_logits(moved, action, observation))
        assert torch.equal(model.grouped_logits(state[None], action[:1], observation[:1]),
                           model.grouped_logits(moved[None], action[:1], observation[:1]))
    # the same network reading every feature: the nuisance moves its score
    full = LikelihoodModel(6, 1, 3, hidden_dim=32, num_layers=2, form="gaussian_shared")
    with torch.no_grad():
        assert not torch.equal(full(state, action, observation), full(moved, action, observation))


def test_maximum_likelihood_alone_skips_the_score_matrix_and_reports_the_nll():
    model = LikelihoodModel(6, 1, 3, hidden_dim=8, num_layers=1, form="gaussian", state_features=[0, 1, 2])
    state, observation = _world(16, torch.Generator().manual_seed(0))
    td = TensorDict({"next_state": state, "action": torch.zeros(16, dtype=torch.long), "observation": observation}, [16])
    loss = ContrastiveLikelihoodLoss(model, nll_weight=1.0, contrastive_weight=0.0)
    out = loss(td)
    assert sorted(out.keys()) == ["likelihood_nll", "loss_likelihood"]
    with torch.no_grad():
        expected = -model(state, torch.zeros(16, dtype=torch.long), observation).mean()
    assert out["loss_likelihood"].item() == pytest.approx(expected.item(), rel=1e-5)
    with pytest.raises(ValueError, match="nothing would be trained"):
        ContrastiveLikelihoodLoss(model, contrastive_weight=0.0)
    with pytest.raises(ValueError, match="likelihood_contrastive_weight"):
        TrainingConfig(likelihood_contrastive_weight=0.0).validate()


def test_state_features_are_checked():
    with pytest.raises(ValueError, match="state_features"):
        LikelihoodModel(3, 1, 2, state_features=[0, 3])
    with pytest.raises(ValueError, match="state_features"):
        LikelihoodModel(3, 1, 2, state_features=[1, 1])
    # Fourier restriction flags are over the whole state, mapped onto the features read
    model = LikelihoodModel(4, 1, 2, hidden_dim=8, fourier_features=4, state_features=[1, 3])
    model.restrict_state_fourier(torch.tensor([False, False, False, True]))
    assert model.state_frequencies.shape == (2, 4)
    assert torch.equal(model.state_frequencies[0], torch.zeros(4)) and model.state_frequencies[1].abs().sum() > 0


def test_state_keys_parse_and_stay_out_of_older_provenance():
    assert TrainingConfig(likelihood_state_keys="position, wall_config").validate().likelihood_state_keys == (
        "position", "wall_config")
    assert TrainingConfig(likelihood_state_keys="all").validate().likelihood_state_keys == ()
    assert TrainingConfig().validate().likelihood_state_keys is None
    _, digest = stage_config(TrainingConfig(), "likelihood")
    assert stage_config(TrainingConfig(likelihood_state_keys=()), "likelihood")[1] == digest
    on, on_digest = stage_config(TrainingConfig(likelihood_state_keys=("position",)), "likelihood")
    assert on["likelihood_state_keys"] == ["position"] and on_digest != digest


TINY = TrainingConfig(diffusion_steps=2, distill_steps=2, likelihood_steps=2, batch_size=32, likelihood_batch_size=16,
                      hidden_dim=16, num_layers=1, num_ode_steps=2, distill_noise_draws=1, checkpoint_every=2,
                      log_every=2, likelihood_ensemble=1)
QUIET = dict(progress=False, verbose=False, logger="none")


def _trained_index(run):
    model = LearnedPOMDPModel.load(run / "learned_model.pt", FloorPositioning())
    recorded = json.loads((run / "config.json").read_text())["config"]["likelihood_state_keys"]
    return model.likelihood.state_index, recorded


def test_training_reads_the_problems_declared_keys_unless_told_otherwise(floor_data_dir, tmp_path, monkeypatch):
    train_voila(floor_data_dir, tmp_path / "plain", config=TINY, **QUIET)
    assert _trained_index(tmp_path / "plain") == (None, [])  # nothing declared: every feature, as before
    monkeypatch.setattr(FloorPositioning, "likelihood_state_keys", ("position",), raising=False)
    train_voila(floor_data_dir, tmp_path / "declared", config=TINY, **QUIET)
    index, recorded = _trained_index(tmp_path / "declared")
    assert index.tolist() == [0, 1] and recorded == ["position"]
    train_voila(floor_data_dir, tmp_path / "all", config=TrainingConfig(**{**TINY.__dict__, "likelihood_state_keys": "all"}),
                **QUIET)
    assert _trained_index(tmp_path / "all") == (None, [])
    bad = TrainingConfig(**{**TINY.__dict__, "likelihood_state_keys": ("velocity",)})
    with pytest.raises(ValueError, match=r"likelihood_state_keys \['velocity'\] are not state leaves"):
        train_voila(floor_data_dir, tmp_path / "bad", config=bad, **QUIET)


def test_a_bounded_integer_leaf_is_read_one_hot():
    from torchrl.data import Bounded, Composite, Unbounded

    from torchrl_voila.data.codec import SpecCodec
    from torchrl_voila.trainers.training import _likelihood_state_inputs

    codec = SpecCodec(Composite(position=Unbounded(shape=(3,)), speed=Unbounded(shape=(2,)),
                                config=Bounded(1, 5, shape=(), dtype=torch.int64)))
    assert _likelihood_state_inputs(codec, ("position", "config")) == ([0, 1, 2], [(5, 1, 5)])
    assert _likelihood_state_inputs(codec, ("speed",)) == ([3, 4], [])
    model = LikelihoodModel(6, 1, 3, hidden_dim=8, state_features=[0, 1, 2], state_classes=[(5, 1, 5)])
    state = torch.zeros(4, 6)
    state[:, 5] = torch.tensor([1.0, 3.0, 5.0, 7.0])  # 7: no class of the leaf
    assert model._state_classes_onehot(state).tolist() == [[1, 0, 0, 0, 0], [0, 0, 1, 0, 0], [0, 0, 0, 0, 1],
                                                          [0, 0, 0, 0, 0]]
    with torch.no_grad():
        scores = model(state, torch.zeros(4, dtype=torch.long), torch.zeros(4, 3))
    assert len(set(scores.tolist())) == 4  # each id its own input
    with pytest.raises(ValueError, match="state_classes needs state_features"):
        LikelihoodModel(6, 1, 3, state_classes=[(5, 1, 5)])
    with pytest.raises(ValueError, match="distinct"):
        LikelihoodModel(6, 1, 3, state_features=[5], state_classes=[(5, 1, 5)])


def test_a_problems_training_defaults_fill_only_the_fields_left_at_their_defaults(floor_data_dir, tmp_path, monkeypatch):
    monkeypatch.setattr(FloorPositioning, "training_defaults",
                        {"likelihood_hidden_dim": 24, "likelihood_steps": 3, "likelihood_form": "gaussian_shared",
                         "likelihood_nll_weight": 1.0, "likelihood_contrastive_weight": 0.0,
                         "likelihood_exponent": 0.1}, raising=False)
    train_voila(floor_data_dir, tmp_path / "declared", config=TINY, **QUIET)
    recorded = json.loads((tmp_path / "declared" / "config.json").read_text())["config"]
    # likelihood_steps=2 is TINY's own value, so it stays; the fields TINY leaves alone follow the problem
    assert (recorded["likelihood_hidden_dim"], recorded["likelihood_steps"], recorded["likelihood_form"]) == (
        24, 2, "gaussian_shared")
    model = LearnedPOMDPModel.load(tmp_path / "declared" / "learned_model.pt", FloorPositioning())
    assert model.likelihood.form == "gaussian_shared" and model.likelihood.net.cond_projection.out_features == 24
    assert model.likelihood_exponent == 0.1  # saved with the model
    off = TrainingConfig(**{**TINY.__dict__, "problem_defaults": False})
    train_voila(floor_data_dir, tmp_path / "off", config=off, **QUIET)
    assert json.loads((tmp_path / "off" / "config.json").read_text())["config"]["likelihood_form"] == "joint"
    assert LearnedPOMDPModel.load(tmp_path / "off" / "learned_model.pt", FloorPositioning()).likelihood_exponent == 0.3
    monkeypatch.setattr(FloorPositioning, "training_defaults", {"likelihood_width": 8})
    with pytest.raises(ValueError, match=r"\['likelihood_width'\] are not TrainingConfig fields"):
        train_voila(floor_data_dir, tmp_path / "bad", config=TINY, **QUIET)


def test_a_flag_given_on_the_command_line_is_kept_even_at_the_package_default():
    from torchrl_voila.cli.main import build_parser
    from torchrl_voila.cli.train import config_from_args

    class Task:
        training_defaults = {"likelihood_form": "gaussian_shared", "likelihood_steps": 12000}

    args = build_parser().parse_args(["train", "--data", "d", "--out", "r", "--likelihood-form", "joint"])
    config = config_from_args(args).validate()
    assert config.explicit_fields == ("likelihood_form",)
    out = with_problem_defaults(config, Task())
    # the flag's value equals the package default, and still wins; the unset field takes the problem's
    assert (out.likelihood_form, out.likelihood_steps) == ("joint", 12000)
    with pytest.raises(ValueError, match="explicit_fields must name TrainingConfig fields"):
        TrainingConfig(explicit_fields=("no_such_field",)).validate()
