"""The image autoencoder stage, the latent learned model and the encoder env transform (issue 17)."""
from __future__ import annotations

import dataclasses

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_voila.data import collect_transitions
from torchrl_voila.envs import ImageEncoderTransform, LearnedPOMDPModel, POMDPInputError, make
from torchrl_voila.io import CheckpointError
from torchrl_voila.modules import ImageAutoencoder, ImageEncoder
from torchrl_voila.trainers.checkpoint import load_checkpoint
from torchrl_voila.trainers.stages import train_stage
from torchrl_voila.trainers.training import ProvenanceError, TrainingConfig, train_voila

pytestmark = pytest.mark.usefixtures("one_thread")

IMAGE = 8  # LeggedNavigation's frame side here: 3x8x8 renders and trains in milliseconds
TINY = TrainingConfig(
    autoencoder_steps=6, diffusion_steps=4, distill_steps=3, likelihood_steps=3, batch_size=32,
    autoencoder_batch_size=16, latent_dim=8, autoencoder_channels=(4, 8), likelihood_batch_size=16,
    likelihood_ensemble=1, hidden_dim=16, num_layers=1, num_ode_steps=2, distill_noise_draws=1, log_every=2,
    checkpoint_every=2, likelihood_neighbour_pool=64,
)
QUIET = dict(progress=False, verbose=False, logger="none")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny LeggedNavigation data set (3x8x8 frames) trained through every stage."""
    root = tmp_path_factory.mktemp("image")
    collect_transitions("legged_navigation", 128, root / "data", problem_kwargs={"image_size": IMAGE},
                        envs_per_worker=16, frames_per_batch=64, progress=False, verbose=False)
    steps = []
    summary = train_voila(root / "data", root / "run", config=TINY, on_step=lambda s, k, m: steps.append((s, k)),
                          **QUIET)
    return root, summary, steps


def _frames(n: int, seed: int = 0) -> torch.Tensor:
    env = make("legged_navigation", image_size=IMAGE, batch_size=[n], seed=seed)
    return env.rollout(2)["next", "observation"][:, -1]


def test_an_image_problem_trains_the_autoencoder_first_then_every_stage_in_its_latent(trained):
    root, summary, steps = trained
    order = ["autoencoder", "diffusion", "distill", "likelihood"]
    assert steps == [(s, k) for s in order for k in range(1, TINY.steps(s) + 1)]
    assert list(summary["stages"]) == order and summary["latent_dim"] == TINY.latent_dim
    autoencoder = load_checkpoint(root / "run" / "checkpoints" / "autoencoder.pt", kind="stage")
    assert autoencoder["step"] == TINY.autoencoder_steps and "loss_autoencoder" in autoencoder["metrics"]
    # the data were encoded once: the observation networks see 8 latent features, not 3 * 8 * 8 pixels
    diffusion = load_checkpoint(root / "run" / "checkpoints" / "diffusion.pt", kind="stage")
    observation_scale = diffusion["networks"]["observation_denoiser"]["sample_normalizer.scale"]
    assert observation_scale.shape == (TINY.latent_dim,)
    assert diffusion["provenance"]["upstream"]["autoencoder"] is not None


def test_the_saved_model_restores_the_encoder_and_encodes_real_frames_deterministically(trained):
    root, summary, _ = trained
    model = LearnedPOMDPModel.load(summary["learned_model"])
    assert isinstance(model.observation_encoder, ImageEncoder)
    assert model.observation_spec.shape == (TINY.latent_dim,) and model.observation_spec.dtype == torch.float32
    assert model.raw_observation_spec.shape == (3, IMAGE, IMAGE) and model.observation_codec.dim == TINY.latent_dim
    # the encoder's weights are the autoencoder stage's
    stage = load_checkpoint(root / "run" / "checkpoints" / "autoencoder.pt", kind="stage")["networks"]["autoencoder"]
    for key, value in model.observation_encoder.state_dict().items():
        assert torch.equal(value, stage[f"encoder.{key}"]), key
    frames = _frames(5)
    latent = model.encode_observation(frames)
    assert latent.shape == (5, TINY.latent_dim) and latent.dtype == torch.float32
    assert torch.equal(latent, model.encode_observation(frames)) and torch.isfinite(latent).all()
    assert torch.equal(model.encode_observation(latent), latent)  # latents pass through
    assert torch.equal(LearnedPOMDPModel.load_observation_encoder(summary["learned_model"])(frames), latent)
    # f_Z samples latents; the likelihood weighs a frame as its latent
    belief = model.initial_belief(5)
    out = model.step(belief.set("action", torch.zeros(5, dtype=torch.long)))
    assert out["next", "observation"].shape == (5, TINY.latent_dim)
    action = torch.zeros(5, dtype=torch.long)
    by_frame = model.observation_log_prob(out["next", "state"], action, frames)
    assert torch.equal(by_frame, model.observation_log_prob(out["next", "state"], action, latent))


def test_vopp_plans_with_the_image_model_in_the_real_env(trained):
    from torchrl_voila.planners import VOPPPlanner

    _, summary, _ = trained
    model = LearnedPOMDPModel.load(summary["learned_model"])
    policy = VOPPPlanner(model, time_budget=0.05, num_simulations=32, num_particles=32, seed=0)
    rollout = make("legged_navigation", image_size=IMAGE, seed=0).rollout(2, policy=policy)
    assert rollout["next", "observation"].shape == (2, 3, IMAGE, IMAGE)  # the env's frames, filtered as latents
    assert bool(((rollout["action"] >= 0) & (rollout["action"] < model.num_actions)).all())


def test_a_trained_image_run_is_skipped_and_a_changed_latent_is_named(trained):
    root, _, _ = trained
    calls = []
    train_voila(root / "data", root / "run", config=TINY, on_step=lambda s, k, m: calls.append(s), **QUIET)
    assert calls == []
    with pytest.raises(ProvenanceError, match="latent_dim=8, now latent_dim=16"):
        train_voila(root / "data", root / "run", config=dataclasses.replace(TINY, latent_dim=16), **QUIET)
    with pytest.raises(ValueError, match="autoencoder_channels"):
        dataclasses.replace(TINY, autoencoder_channels=()).validate()


def test_the_autoencoder_stage_learns_the_images_and_resumes_exactly(tmp_path):
    from torchrl_voila.objectives import AutoencoderLoss

    # 64 synthetic frames: a bright square of one of 4 colours at one of 9 places on a dark floor
    gen = torch.Generator().manual_seed(0)
    images = torch.full((64, 3, 8, 8), 30, dtype=torch.uint8)
    colours = torch.tensor([[250, 40, 40], [40, 250, 40], [40, 40, 250], [250, 250, 40]], dtype=torch.uint8)
    for i, (row, col, colour) in enumerate(zip(torch.randint(0, 3, (64,), generator=gen).tolist(),
                                               torch.randint(0, 3, (64,), generator=gen).tolist(),
                                               torch.randint(0, 4, (64,), generator=gen).tolist())):
        images[i, :, 2 * row:2 * row + 3, 2 * col:2 * col + 3] = colours[colour].reshape(3, 1, 1)
    data = TensorDict({"image": images}, [64], device="cpu")
    pixels = images.float() / 255
    best_constant = float((pixels - pixels.mean(0)).square().mean())  # the mean image's loss

    def stage(config, path, checkpoint=None, on_step=None, seed=0):
        torch.manual_seed(seed)
        nets = {"autoencoder": ImageAutoencoder((3, 8, 8), 8, channels=(8, 16))}
        train_stage("autoencoder", data, nets, {}, config.validate(), path, checkpoint, [], False, on_step)
        return nets["autoencoder"]

    def loss_of(autoencoder):
        loss = AutoencoderLoss(autoencoder)
        with torch.no_grad():
            return float(loss(data)["loss_autoencoder"])

    config = dataclasses.replace(TINY, autoencoder_steps=150, autoencoder_batch_size=32, learning_rate=1e-2,
                                 log_every=25, checkpoint_every=1000)
    torch.manual_seed(0)
    untrained = loss_of(ImageAutoencoder((3, 8, 8), 8, channels=(8, 16)))
    trained = stage(config, tmp_path / "a.pt")
    # well below where it started, and below the best constant image: it encodes where the square is
    assert loss_of(trained) < 0.3 * untrained and loss_of(trained) < 0.75 * best_constant
    history = load_checkpoint(tmp_path / "a.pt", kind="stage")["history"]
    assert [step for step, _ in history] == [25, 50, 75, 100, 125, 150]

    # an interrupted stage resumes from its checkpoint to the same weights
    short = dataclasses.replace(config, autoencoder_steps=20, checkpoint_every=10)
    reference = stage(short, tmp_path / "b.pt")

    class Stop(Exception):
        pass

    def stop(name, step, metrics):
        if step == 15:
            raise Stop

    with pytest.raises(Stop):
        stage(short, tmp_path / "c.pt", on_step=stop)
    checkpoint = load_checkpoint(tmp_path / "c.pt", kind="stage")
    assert checkpoint["step"] == 10
    resumed = stage(short, tmp_path / "c.pt", checkpoint=checkpoint, seed=1)  # another init: the checkpoint wins
    for key, value in reference.state_dict().items():
        assert torch.equal(value, resumed.state_dict()[key]), key


def test_encoder_transform_loads_the_saved_encoder_and_passes_the_env_spec_checks(trained):
    _, summary, _ = trained
    encoder = LearnedPOMDPModel.load_observation_encoder(summary["learned_model"])
    env = make("legged_navigation", image_size=IMAGE, batch_size=[3], seed=0)
    env = env.append_transform(ImageEncoderTransform(summary["learned_model"]))
    assert env.observation_spec["latent"].shape == (3, TINY.latent_dim)
    assert "observation" not in env.observation_spec.keys()
    check_env_specs(env, seed=0)
    # the latent is the encoder's of the frame (the frame kept with del_keys=False)
    keep = make("legged_navigation", image_size=IMAGE, batch_size=[3], seed=0).append_transform(
        ImageEncoderTransform(encoder, del_keys=False))
    rollout = keep.rollout(2)
    assert torch.equal(rollout["next", "latent"], encoder(rollout["next", "observation"]))
    # an out key equal to its in key replaces the frame by its latent
    swap = make("legged_navigation", image_size=IMAGE, seed=0).append_transform(
        ImageEncoderTransform(encoder, out_keys=["observation"]))
    assert swap.observation_spec["observation"].shape == (TINY.latent_dim,)
    assert swap.reset()["observation"].shape == (TINY.latent_dim,)


def test_encoder_errors_are_named(tmp_path):
    from torchrl_voila.envs.problems.floor_positioning import FloorPositioning
    from torchrl_voila.modules import Generator, LikelihoodModel

    task = FloorPositioning(seed=0)
    nets = dict(transition_generator=Generator(2, 2, 9, hidden_dim=8, num_layers=1),
                observation_generator=Generator(4, 2, 9, hidden_dim=8, num_layers=1),
                likelihood=LikelihoodModel(2, 9, 4, hidden_dim=8, num_layers=1))
    kwargs = {"transition_generator": dict(sample_dim=2, cond_dim=2, num_actions=9, hidden_dim=8, num_layers=1),
              "observation_generator": dict(sample_dim=4, cond_dim=2, num_actions=9, hidden_dim=8, num_layers=1),
              "likelihood": dict(state_dim=2, num_actions=9, obs_dim=4, hidden_dim=8, num_layers=1)}
    LearnedPOMDPModel(task, **nets, network_kwargs=kwargs).save(tmp_path / "floor.pt")
    with pytest.raises(CheckpointError, match="holds no observation_encoder"):
        LearnedPOMDPModel.load_observation_encoder(tmp_path / "floor.pt")
    with pytest.raises(ValueError, match=r"reads images of shape \(3, 8, 8\), but FloorPositioning observes \(4,\)"):
        LearnedPOMDPModel(task, **nets, observation_encoder=ImageEncoder((3, 8, 8), 4, channels=(4,)))
    with pytest.raises(TypeError, match="needs an ImageEncoder"):
        ImageEncoderTransform(torch.nn.Linear(2, 2))
    tiny_encoder = ImageEncoder((3, 8, 8), 4, channels=(4,))
    env = make("floor_positioning", seed=0).append_transform(ImageEncoderTransform(tiny_encoder))
    with pytest.raises(ValueError, match=r"observation 'observation' must be an image of shape \(3, 8, 8\)"):
        env.observation_spec
    with pytest.raises(POMDPInputError, match=r"images must be \[\.\.\., 3, 8, 8\]"):
        ImageEncoderTransform(ImageEncoder((3, 8, 8), 4, channels=(4,)))._apply_transform(torch.zeros(2, 4))
    with pytest.raises(ValueError, match="stage 'autoencoder' is for image observations"):
        folder = tmp_path / "data"
        collect_transitions("tiger", 8, folder, envs_per_worker=4, frames_per_batch=8, progress=False, verbose=False)
        train_voila(folder, tmp_path / "run", stage="autoencoder", config=TINY, **QUIET)
