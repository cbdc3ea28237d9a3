"""Training draws minibatches from the data set's storage and encodes them one by one (issue 15)."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_voila.data import NeighbourhoodSampler, SpecCodec, collect_transitions, flatten_transitions, load_transitions
from torchrl_voila.data import state_codecs
from torchrl_voila.envs import make_model
from torchrl_voila.modules.networks import FeatureMoments, FeatureNormalizer
from torchrl_voila.trainers.learning_set import LearningSet, transition_tuples
from torchrl_voila.trainers.stages import fit_stage_normalization
from torchrl_voila.trainers.training import TrainingConfig, build_networks

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def navigation(tmp_path_factory):
    """A Navigation data set: one-hot cells and bit masks, so encoded rows are far larger than raw ones."""
    folder = tmp_path_factory.mktemp("nav") / "data"
    collect_transitions("navigation", 600, folder, envs_per_worker=8, progress=False, verbose=False)
    model = make_model("navigation")
    codecs = state_codecs(model)
    raw = load_transitions(folder).storage[:]
    data = transition_tuples(raw, codecs.input, SpecCodec(model.observation_spec), codecs.target, residual=True)
    return model, codecs, raw, data


def _whole(model, codecs, raw) -> TensorDict:
    """The encoding of every row at once (what training held in memory before)."""
    flat = flatten_transitions(raw, codecs.input, SpecCodec(model.observation_spec), target_codec=codecs.target)
    flat["transition_target"] = flat.pop("next_target") - flat.pop("state_target")
    return flat


def test_batches_are_gathered_from_the_mapped_files_and_encoded_like_the_whole_set(navigation):
    model, codecs, raw, data = navigation
    whole = _whole(model, codecs, raw)
    buffer = data.replay_buffer(32, torch.Generator().manual_seed(3))
    # The buffer's storage is the data set's read-only mapping itself, not a copy of it.
    stored = buffer.storage[:]
    assert stored["state", "occupancy"].data_ptr() == raw["state", "occupancy"].data_ptr()
    assert stored["next", "observation"].data_ptr() == raw["next", "observation"].data_ptr()
    assert "traj_id" not in stored.keys()  # leaves training does not read are not even gathered
    # A sample is the whole-set encoding of the sampled rows, key for key.
    batch, info = buffer.sample(return_info=True)
    expected = whole[info["index"]]
    assert set(expected.keys()) <= set(batch.keys())
    for key in expected.keys():
        assert torch.equal(batch[key], expected[key]), key
    assert batch["state"].shape == (32, codecs.input.dim) and batch["state"].dtype == torch.float32
    # Chunks cover every row once, in order.
    assert torch.equal(torch.cat([chunk["next_state"] for chunk in data.chunks(250)]), whole["next_state"])


def test_the_same_generator_seed_draws_the_same_minibatches(navigation):
    *_, data = navigation
    first, second = (data.replay_buffer(16, torch.Generator().manual_seed(7)) for _ in range(2))
    for _ in range(3):
        a, b = first.sample(), second.sample()
        assert torch.equal(a["state"], b["state"]) and torch.equal(a["action"], b["action"])


def test_streaming_statistics_equal_those_of_the_whole_set(navigation):
    model, codecs, raw, data = navigation
    whole = _whole(model, codecs, raw)
    moments = data.moments(["transition_target", "state", "observation", "next_state"], chunk_rows=97)
    for key, stats in moments.items():
        column = whole[key].double()
        assert stats.count == len(raw)
        torch.testing.assert_close(stats.mean, column.mean(0), rtol=0, atol=1e-12)
        torch.testing.assert_close(stats.std, column.std(0, unbiased=False), rtol=0, atol=1e-12)
    # The networks get the statistics a fit on the whole encoded set gives.
    config = TrainingConfig(hidden_dim=8, num_layers=1, likelihood_ensemble=1)
    nets = {name: net for name, (net, _) in build_networks(codecs.input.dim, SpecCodec(model.observation_spec).dim,
                                                           model.num_actions, config, codecs.target.dim).items()}
    fit_stage_normalization(nets, data, "diffusion")
    reference = FeatureNormalizer(codecs.input.dim).fit(whole["state"])
    torch.testing.assert_close(nets["transition_denoiser"].cond_normalizer.loc, reference.loc)
    torch.testing.assert_close(nets["transition_denoiser"].cond_normalizer.scale, reference.scale)


def test_moments_refuse_non_finite_rows_and_normalizers_refuse_empty_moments():
    with pytest.raises(ValueError, match="NaN or infinite"):
        FeatureMoments(2).update(torch.tensor([[0.0, float("nan")]]))
    with pytest.raises(ValueError, match="at least one row"):
        FeatureNormalizer(2).fit(FeatureMoments(2))
    with pytest.raises(ValueError, match="moments of 3 features"):
        FeatureNormalizer(3).fit(FeatureMoments(2).update(torch.zeros(4, 2)))


def test_neighbourhoods_over_raw_rows_equal_those_over_encoded_rows(navigation):
    """The likelihood's sampler finds neighbours in the encoded observation, read from the raw rows."""
    model, codecs, raw, data = navigation
    whole = _whole(model, codecs, raw)
    key, features = data.source("observation")
    assert key == ("next", "observation")
    on_raw = data.replay_buffer(32, torch.Generator().manual_seed(5),
                                NeighbourhoodSampler(key, cluster_size=4, pool_size=200, features=features))
    on_encoded = TensorDictReplayBuffer(storage=LazyTensorStorage(len(whole)), batch_size=32,
                                        sampler=NeighbourhoodSampler("observation", cluster_size=4, pool_size=200),
                                        generator=torch.Generator().manual_seed(5))
    on_encoded.extend(whole)
    for _ in range(2):
        a, b = on_raw.sample(), on_encoded.sample()
        assert torch.equal(a["observation"], b["observation"]) and torch.equal(a["state"], b["state"])


def test_bad_rows_are_named():
    with pytest.raises(ValueError, match="1-D TensorDict"):
        LearningSet(TensorDict({"x": torch.zeros(2, 3)}, [2, 3]))
    model = make_model("floor_positioning")
    codecs = state_codecs(model)
    with pytest.raises(KeyError, match="the rows have no .*observation"):
        transition_tuples(TensorDict({"state": {"position": torch.zeros(2, 2)}, "action": torch.zeros(2),
                                      "next": {"state": {"position": torch.zeros(2, 2)}}}, [2]),
                          codecs.input, SpecCodec(model.observation_spec), codecs.target, residual=True)
