"""VOiLA's networks and losses on toy problems with known answers (paper section III-B-2).

The conditional toy is bimodal: ``s ~ U(-1, 1)``, ``a in {0, 1}``,
``s' = s +/- (a + 1)`` with probability 1/2 each, plus N(0, 0.05^2) noise. A model that
averages the modes (what a regression would do) is caught by the per-mode fractions and by the
energy distance to true samples, measured against a unimodal Gaussian with the right mean and
variance.
"""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_voila.envs.validation import POMDPInputError
from torchrl_voila.modules import (
    ConditionalMLP,
    Denoiser,
    FeatureNormalizer,
    Generator,
    ImageAutoencoder,
    LikelihoodModel,
    NoiseSchedule,
    ode_sample,
)
from torchrl_voila.objectives import (
    AutoencoderLoss,
    ContrastiveLikelihoodLoss,
    DiffusionLoss,
    DistillationLoss,
)

HIDDEN = 64
NOISE_STD = 0.05


def bimodal_data(n: int, generator: torch.Generator):
    """``(s [n, 1], a [n], s' [n, 1])`` of the toy transition."""
    state = torch.rand(n, 1, generator=generator) * 2 - 1
    action = torch.randint(2, (n,), generator=generator)
    sign = torch.randint(2, (n, 1), generator=generator) * 2 - 1
    next_state = state + (action[:, None] + 1) * sign + NOISE_STD * torch.randn(n, 1, generator=generator)
    return state, action, next_state


def true_next_states(state: float, action: int, n: int, generator: torch.Generator) -> torch.Tensor:
    sign = torch.randint(2, (n, 1), generator=generator) * 2 - 1
    return state + (action + 1) * sign + NOISE_STD * torch.randn(n, 1, generator=generator)


def energy_distance(x: torch.Tensor, y: torch.Tensor) -> float:
    """Two-sample energy distance ``2 E|X-Y| - E|X-X'| - E|Y-Y'|`` (0 iff same law)."""
    return float(2 * torch.cdist(x, y).mean() - torch.cdist(x, x).mean() - torch.cdist(y, y).mean())


def mode_fractions(samples: torch.Tensor, state: float, action: int, width: float = 0.3):
    """Fractions of ``samples`` within ``width`` of the upper and of the lower mode."""
    gap = action + 1
    upper = ((samples - (state + gap)).abs() < width).float().mean().item()
    lower = ((samples - (state - gap)).abs() < width).float().mean().item()
    return upper, lower


def assert_matches_bimodal(sample_fn, generator: torch.Generator, n: int = 2000) -> None:
    """``sample_fn(cond, action) -> samples`` reproduces both modes at two conditions."""
    for state, action in ((0.3, 0), (-0.5, 1)):
        cond = torch.full((n, 1), state)
        acts = torch.full((n,), action)
        samples = sample_fn(cond, acts)
        upper, lower = mode_fractions(samples, state, action)
        assert abs(upper - 0.5) < 0.1 and abs(lower - 0.5) < 0.1, (state, action, upper, lower)
        assert upper + lower > 0.9, (state, action, upper, lower)
        truth = true_next_states(state, action, n, generator)
        unimodal = truth.mean() + truth.std() * torch.randn(n, 1, generator=generator)
        distance = energy_distance(samples, truth)
        assert distance < 0.25 * energy_distance(unimodal, truth), (state, action, distance)


def mean_of(values, sl):
    chunk = values[sl]
    return sum(chunk) / len(chunk)


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def toy_data():
    generator = torch.Generator().manual_seed(0)
    state, action, next_state = bimodal_data(20_000, generator)
    return state, action, next_state


@pytest.fixture(scope="module")
def trained_denoiser(toy_data):
    """A denoiser trained for 1,200 steps with DiffusionLoss; returns (denoiser, loss history)."""
    torch.manual_seed(0)
    state, action, next_state = toy_data
    denoiser = Denoiser(1, 1, 2, hidden_dim=HIDDEN).fit_normalization(next_state, state)
    loss_fn = DiffusionLoss(denoiser, generator=torch.Generator().manual_seed(1))
    optimizer = torch.optim.Adam(denoiser.parameters(), lr=2e-3)
    batches = torch.Generator().manual_seed(2)
    history = []
    for _ in range(1200):
        idx = torch.randint(len(action), (256,), generator=batches)
        td = TensorDict(sample=next_state[idx], cond=state[idx], action=action[idx], batch_size=[256])
        loss = loss_fn(td)["loss_diffusion"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        history.append(loss.item())
    return denoiser.eval(), history


@pytest.fixture(scope="module")
def distilled_generator(toy_data, trained_denoiser):
    """A generator distilled from the trained denoiser on precomputed teacher samples."""
    torch.manual_seed(0)
    state, action, _ = toy_data
    denoiser, _ = trained_denoiser
    generator = Generator(1, 1, 2, hidden_dim=HIDDEN).copy_normalization(denoiser)
    loss_fn = DistillationLoss(generator, denoiser, num_ode_steps=32, noise_generator=torch.Generator().manual_seed(3))
    teacher_set = loss_fn.precompute_teacher(TensorDict(cond=state[:8192], action=action[:8192], batch_size=[8192]))
    optimizer = torch.optim.Adam(generator.parameters(), lr=2e-3)
    batches = torch.Generator().manual_seed(4)
    history = []
    for _ in range(1200):
        idx = torch.randint(8192, (256,), generator=batches)
        loss = loss_fn(teacher_set[idx])["loss_distillation"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        history.append(loss.item())
    return generator.eval(), history, loss_fn, teacher_set


def test_bimodal_check_rejects_mode_averaging_and_mode_dropping_samplers():
    """The two-sample check used below can fail: a regression-like or a one-mode sampler fails it."""
    rng = torch.Generator().manual_seed(40)

    def averaging(cond, action):  # right mean and variance, one broad mode
        return cond + (action[:, None] + 1.0) * torch.randn(len(action), 1, generator=rng)

    def one_mode(cond, action):
        return cond + (action[:, None] + 1.0) + NOISE_STD * torch.randn(len(action), 1, generator=rng)

    for sampler in (averaging, one_mode):
        with pytest.raises(AssertionError):
            assert_matches_bimodal(sampler, torch.Generator().manual_seed(41))


# ----------------------------------------------------------------------------- schedule / sampler


def test_schedule_is_variance_preserving_and_inverts_velocity():
    schedule = NoiseSchedule()
    t = torch.linspace(0, 1, 11)
    torch.testing.assert_close(schedule.alpha(t) ** 2 + schedule.sigma(t) ** 2, torch.ones(11))
    assert schedule.alpha(torch.tensor(0.0)) == 1 and schedule.sigma(torch.tensor(0.0)) == 0
    x0, eps = torch.randn(11, 3), torch.randn(11, 3)
    x_t = schedule.add_noise(x0, eps, t)
    x0_hat, eps_hat = schedule.split_velocity(x_t, schedule.velocity(x0, eps, t), t)
    torch.testing.assert_close(x0_hat, x0, atol=1e-5, rtol=0)
    torch.testing.assert_close(eps_hat, eps, atol=1e-5, rtol=0)


class _OracleDenoiser(Denoiser):
    """The exact velocity for data concentrated at one point ``x0``: ``v = (alpha x_t - x0) / sigma``."""

    def __init__(self, x0: float):
        super().__init__(1, 1, 1, hidden_dim=4)
        self.x0 = x0

    def predict_velocity(self, x_t, t, encoded_cond, action):
        schedule = NoiseSchedule()
        alpha, sigma = schedule.alpha(t)[:, None], schedule.sigma(t)[:, None]
        return (alpha * x_t - self.x0) / sigma  # from x0_hat = alpha x_t - sigma v = x0


def test_ode_sampler_lands_on_the_data_with_an_oracle_velocity():
    denoiser = _OracleDenoiser(x0=0.7)
    noise = torch.randn(50, 1, generator=torch.Generator().manual_seed(0))
    out = ode_sample(denoiser, torch.zeros(50, 1), torch.zeros(50, dtype=torch.long), noise, num_steps=3)
    torch.testing.assert_close(out, torch.full((50, 1), 0.7))


def test_ode_sampler_is_deterministic_and_no_grad():
    denoiser = Denoiser(2, 3, 4, hidden_dim=16)
    cond, action = torch.randn(8, 3), torch.randint(4, (8,))
    noise = torch.randn(8, 2)
    first = ode_sample(denoiser, cond, action, noise, num_steps=5)
    second = ode_sample(denoiser, cond, action, noise, num_steps=5)
    assert torch.equal(first, second) and not first.requires_grad
    with pytest.raises(ValueError, match="num_steps"):
        ode_sample(denoiser, cond, action, noise, num_steps=0)


# ----------------------------------------------------------------------------- diffusion + distillation


def test_diffusion_loss_decreases(trained_denoiser):
    _, history = trained_denoiser
    assert mean_of(history, slice(-100, None)) < 0.8 * mean_of(history, slice(0, 50))


def test_ode_sampler_reproduces_both_modes(trained_denoiser):
    denoiser, _ = trained_denoiser
    noise_rng = torch.Generator().manual_seed(10)

    def sample(cond, action):
        return ode_sample(denoiser, cond, action, torch.randn(len(action), 1, generator=noise_rng), num_steps=32)

    assert_matches_bimodal(sample, torch.Generator().manual_seed(11))


def test_distillation_loss_decreases_and_generator_reproduces_both_modes(distilled_generator):
    generator, history, _, _ = distilled_generator
    assert mean_of(history, slice(-100, None)) < 0.2 * mean_of(history, slice(0, 50))
    noise_rng = torch.Generator().manual_seed(12)

    def sample(cond, action):
        with torch.no_grad():
            return generator.sample(cond, action, generator=noise_rng)

    assert_matches_bimodal(sample, torch.Generator().manual_seed(13))


def test_distillation_precomputed_teacher_equals_on_the_fly_teacher(distilled_generator):
    _, _, loss_fn, teacher_set = distilled_generator
    batch = teacher_set[:64]
    with torch.no_grad():
        precomputed = loss_fn(batch)["loss_distillation"]
        on_the_fly = loss_fn(batch.exclude("teacher_sample"))["loss_distillation"]
    torch.testing.assert_close(precomputed, on_the_fly)
    with pytest.raises(POMDPInputError, match="needs the noise"):
        loss_fn(batch.exclude("noise"))


def test_distillation_loss_trains_only_the_student():
    teacher, student = Denoiser(1, 2, 3, hidden_dim=8), Generator(1, 2, 3, hidden_dim=8)
    loss_fn = DistillationLoss(student, teacher, num_ode_steps=2)
    td = TensorDict(cond=torch.randn(6, 2), action=torch.randint(3, (6,)), batch_size=[6])
    loss_fn(td)["loss_distillation"].backward()
    assert all(p.grad is None for p in teacher.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in student.parameters())
    with pytest.raises(ValueError, match="must match"):
        DistillationLoss(Generator(2, 2, 3, hidden_dim=8), teacher)


def test_diffusion_loss_is_seeded_by_its_generator():
    denoiser = Denoiser(1, 2, 3, hidden_dim=8)
    td = TensorDict(sample=torch.randn(16, 1), cond=torch.randn(16, 2), action=torch.randint(3, (16,)), batch_size=[16])
    values = [
        DiffusionLoss(denoiser, generator=torch.Generator().manual_seed(seed))(td)["loss_diffusion"].item()
        for seed in (5, 5, 6)
    ]
    assert values[0] == values[1] != values[2]


# ----------------------------------------------------------------------------- likelihood


def likelihood_data(n: int, generator: torch.Generator):
    """``o = M_a s' + noise`` with a different linear map per action."""
    maps = torch.tensor([[[1.0, 0.0], [0.0, 1.0]], [[0.0, -1.0], [1.0, 0.0]], [[-1.0, 0.5], [0.5, 1.0]]])
    next_state = torch.rand(n, 2, generator=generator) * 2 - 1
    action = torch.randint(3, (n,), generator=generator)
    observation = torch.einsum("nij,nj->ni", maps[action], next_state) + 0.1 * torch.randn(n, 2, generator=generator)
    return next_state, action, observation


def auc(positive: torch.Tensor, negative: torch.Tensor) -> float:
    """P(positive score > negative score), ties counted half (Mann-Whitney)."""
    scores = torch.cat([positive, negative])
    ranks = torch.empty_like(scores)
    ranks[scores.argsort()] = torch.arange(1, len(scores) + 1, dtype=scores.dtype)
    n_pos, n_neg = len(positive), len(negative)
    return float((ranks[:n_pos].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


@pytest.mark.parametrize("direction", ["both", "states"])
def test_contrastive_likelihood_ranks_matching_tuples_first(direction):
    torch.manual_seed(0)
    data_rng = torch.Generator().manual_seed(20)
    next_state, action, observation = likelihood_data(10_000, data_rng)
    likelihood = LikelihoodModel(2, 3, 2, hidden_dim=32).fit_normalization(next_state, observation)
    loss_fn = ContrastiveLikelihoodLoss(likelihood, direction=direction)
    optimizer = torch.optim.Adam(likelihood.parameters(), lr=3e-3)
    history = []
    for _ in range(300):  # batch 64: the [64, 64] logits matrix holds 63 negatives per tuple
        idx = torch.randint(10_000, (64,), generator=data_rng)
        out = loss_fn(TensorDict(next_state=next_state[idx], action=action[idx], observation=observation[idx], batch_size=[64]))
        optimizer.zero_grad()
        out["loss_likelihood"].backward()
        optimizer.step()
        history.append(out["loss_likelihood"].item())
    assert mean_of(history, slice(-30, None)) < 0.5 * mean_of(history, slice(0, 10))
    # held-out tuples: matching (diagonal) vs mismatched (off-diagonal)
    test_state, test_action, test_obs = likelihood_data(256, torch.Generator().manual_seed(21))
    with torch.no_grad():
        logits = likelihood.pairwise_logits(test_state, test_action, test_obs)
        diagonal = likelihood(test_state, test_action, test_obs)
        held_out = loss_fn(TensorDict(next_state=test_state, action=test_action, observation=test_obs,
                                      batch_size=[256]))
    torch.testing.assert_close(logits.diagonal(), diagonal, atol=1e-5, rtol=1e-5)
    # the reported accuracy is the share of top-ranked matches in the loss's direction(s), far above chance
    labels = torch.arange(256)
    hits = [logits.argmax(0) == labels] + ([logits.argmax(1) == labels] if direction == "both" else [])
    accuracy = float(torch.cat(hits).float().mean())
    assert held_out["likelihood_accuracy"].item() == pytest.approx(accuracy) and accuracy > 10 / 256
    off_diagonal = logits[~torch.eye(256, dtype=torch.bool)]
    assert auc(diagonal, off_diagonal) > 0.9
    # what the particle filter needs: for one observation, the true state outranks the others
    column_ranks = (logits > logits.diagonal()[None, :]).sum(0).float()
    assert column_ranks.median() < 0.05 * 256


def test_contrastive_likelihood_needs_two_tuples():
    loss_fn = ContrastiveLikelihoodLoss(LikelihoodModel(2, 3, 2, hidden_dim=8))
    td = TensorDict(next_state=torch.randn(1, 2), action=torch.zeros(1, dtype=torch.long), observation=torch.randn(1, 2), batch_size=[1])
    with pytest.raises(POMDPInputError, match="at least 2"):
        loss_fn(td)
    with pytest.raises(ValueError, match="direction"):
        ContrastiveLikelihoodLoss(LikelihoodModel(2, 3, 2, hidden_dim=8), direction="sideways")


def test_contrastive_likelihood_drops_masked_rows():
    likelihood = LikelihoodModel(2, 3, 2, hidden_dim=8)
    loss_fn = ContrastiveLikelihoodLoss(likelihood)
    gen = torch.Generator().manual_seed(0)
    td = TensorDict(
        next_state=torch.randn(6, 2, generator=gen),
        action=torch.randint(3, (6,), generator=gen),
        observation=torch.randn(6, 2, generator=gen),
        batch_size=[6],
    )
    mask = torch.tensor([True, True, False, True, False, True])
    masked = td.clone()
    masked["collector", "mask"] = mask
    masked["observation"][~mask] = float("nan")  # padding must not leak into the negatives
    expected = loss_fn(td[mask])["loss_likelihood"]
    torch.testing.assert_close(loss_fn(masked)["loss_likelihood"], expected)


# ----------------------------------------------------------------------------- autoencoder


def low_rank_images(n: int, generator: torch.Generator, size: int = 8, rank: int = 4) -> torch.Tensor:
    """uint8 ``[n, 3, size, size]`` images, each a random convex mix of ``rank`` fixed patterns."""
    patterns = torch.rand(rank, 3, size, size, generator=generator)
    weights = torch.rand(n, rank, generator=generator)
    weights = weights / weights.sum(1, keepdim=True)
    return (255 * torch.einsum("nr,rchw->nchw", weights, patterns)).round().to(torch.uint8)


def test_autoencoder_loss_decreases_below_the_mean_image():
    torch.manual_seed(0)
    data_rng = torch.Generator().manual_seed(30)
    images = low_rank_images(512, data_rng)
    autoencoder = ImageAutoencoder((3, 8, 8), latent_dim=8, channels=(16, 32))
    loss_fn = AutoencoderLoss(autoencoder)
    optimizer = torch.optim.Adam(autoencoder.parameters(), lr=5e-3)
    history = []
    for _ in range(300):
        idx = torch.randint(512, (32,), generator=data_rng)
        loss = loss_fn(TensorDict(image=images[idx], batch_size=[32]))["loss_autoencoder"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        history.append(loss.item())
    pixels = images.float() / 255
    mean_image_mse = (pixels - pixels.mean(0)).pow(2).mean().item()  # the best latent-free answer
    final = mean_of(history, slice(-20, None))
    assert final < 0.2 * mean_of(history, slice(0, 5))
    assert final < 0.25 * mean_image_mse


def test_autoencoder_accepts_both_layouts_and_dtypes():
    autoencoder = ImageAutoencoder((3, 8, 8), latent_dim=4, channels=(4,))
    images = torch.randint(0, 256, (2, 5, 3, 8, 8), dtype=torch.uint8)
    latent = autoencoder.encode(images)
    assert latent.shape == (2, 5, 4)
    torch.testing.assert_close(autoencoder.encode(images.movedim(-3, -1)), latent)
    torch.testing.assert_close(autoencoder.encode(images.float() / 255), latent)
    decoded = autoencoder.decode(latent)
    assert decoded.shape == (2, 5, 3, 8, 8) and decoded.min() >= 0 and decoded.max() <= 1
    with pytest.raises(POMDPInputError, match="expected"):
        autoencoder.encode(torch.zeros(2, 3, 9, 8))
    with pytest.raises(ValueError, match="divisible"):
        ImageAutoencoder((3, 12, 12), channels=(8, 16, 32))


# ----------------------------------------------------------------------------- keys, wrappers, errors


def test_set_keys_remaps_every_loss():
    denoiser = Denoiser(1, 2, 3, hidden_dim=8)
    td = TensorDict(
        {"state": torch.randn(4, 2), "act": torch.randint(3, (4,)), ("next", "state"): torch.randn(4, 1)},
        batch_size=[4],
    )
    loss_fn = DiffusionLoss(denoiser)
    with pytest.raises(KeyError, match="set_keys"):
        loss_fn(td)
    loss_fn.set_keys(sample=("next", "state"), cond="state", action="act")
    assert set(loss_fn.in_keys) == {("next", "state"), "state", "act"}
    assert loss_fn.out_keys == ["loss_diffusion"]
    assert loss_fn(td)["loss_diffusion"].isfinite()
    with pytest.raises(ValueError, match="not an accepted"):
        loss_fn.set_keys(observation="o")

    distill = DistillationLoss(Generator(1, 2, 3, hidden_dim=8), denoiser, num_ode_steps=2)
    distill.set_keys(cond="state", action="act", noise="omega")
    td["omega"] = torch.randn(4, 1)
    assert distill(td)["loss_distillation"].isfinite()

    likelihood = ContrastiveLikelihoodLoss(LikelihoodModel(1, 3, 2, hidden_dim=8))
    likelihood.set_keys(next_state=("next", "state"), action="act", observation="obs")
    td["obs"] = torch.randn(4, 2)
    assert likelihood(td)["loss_likelihood"].isfinite()

    autoencoder = AutoencoderLoss(ImageAutoencoder((3, 8, 8), latent_dim=4, channels=(4,)))
    autoencoder.set_keys(image=("next", "pixels"))
    td["next", "pixels"] = torch.randint(0, 256, (4, 8, 8, 3), dtype=torch.uint8)
    assert autoencoder(td)["loss_autoencoder"].isfinite()


def test_as_module_wraps_networks_for_tensordicts():
    generator = Generator(2, 3, 4, hidden_dim=8)
    module = generator.as_module(in_keys=["state", "action", "omega"], out_keys=[("next", "state")])
    td = TensorDict(state=torch.randn(5, 3), action=torch.randint(4, (5,)), omega=torch.randn(5, 2), batch_size=[5])
    module(td)
    torch.testing.assert_close(td["next", "state"], generator(td["state"], td["action"], td["omega"]))
    built = Generator.as_module(2, 3, 4, hidden_dim=8)  # on the class: build, then wrap
    assert built.in_keys == ["cond", "action", "noise"] and built.out_keys == ["sample"]
    assert Denoiser.as_module(1, 1, 2, hidden_dim=8).in_keys == ["noisy_sample", "time", "cond", "action"]
    lik = LikelihoodModel(2, 3, 2, hidden_dim=8).as_module(out_keys=["logit"])
    td = TensorDict(next_state=torch.randn(5, 2), action=torch.randint(3, (5,)), observation=torch.randn(5, 2), batch_size=[5])
    assert lik(td)["logit"].shape == (5,)
    enc = ImageAutoencoder((3, 8, 8), latent_dim=4, channels=(4,)).as_module("encoder", in_keys=["pixels"])
    assert enc(TensorDict(pixels=torch.zeros(5, 3, 8, 8), batch_size=[5]))["latent"].shape == (5, 4)
    with pytest.raises(ValueError, match="in_keys"):
        generator.as_module(in_keys=["cond"])


def test_bad_shapes_and_actions_give_clear_errors():
    denoiser = Denoiser(2, 3, 4, hidden_dim=8)
    good = dict(x_t=torch.randn(5, 2), t=torch.rand(5), cond=torch.randn(5, 3), action=torch.randint(4, (5,)))
    with pytest.raises(POMDPInputError, match=r"cond has shape \(5, 2\), expected \(5, 3\)"):
        denoiser(**{**good, "cond": torch.randn(5, 2)})
    with pytest.raises(POMDPInputError, match="x_t has shape"):
        denoiser(**{**good, "x_t": torch.randn(5, 1)})
    with pytest.raises(POMDPInputError, match="t must be"):
        denoiser(**{**good, "t": torch.rand(4)})
    with pytest.raises(POMDPInputError, match=r"action ids must lie in \[0, 4\)"):
        denoiser(**{**good, "action": torch.full((5,), 4)})
    with pytest.raises(POMDPInputError, match="integer tensor"):
        denoiser(**{**good, "action": torch.zeros(5)})
    generator = Generator(2, 3, 4, hidden_dim=8)
    with pytest.raises(POMDPInputError, match="noise has shape"):
        generator(torch.randn(5, 3), torch.randint(4, (5,)), torch.randn(5, 3))
    with pytest.raises(POMDPInputError, match="floating-point"):
        generator(torch.zeros(5, 3, dtype=torch.long), torch.randint(4, (5,)), torch.randn(5, 2))
    likelihood = LikelihoodModel(2, 3, 2, hidden_dim=8)
    with pytest.raises(POMDPInputError, match="observation has shape"):
        likelihood(torch.randn(5, 2), torch.randint(3, (5,)), torch.randn(5, 3))
    with pytest.raises(POMDPInputError, match="noise has shape"):
        ode_sample(denoiser, good["cond"], good["action"], torch.randn(5, 3))
    loss_fn = DiffusionLoss(denoiser)
    td = TensorDict(sample=torch.randn(5, 1), cond=good["cond"], action=good["action"], batch_size=[5])
    with pytest.raises(POMDPInputError, match="sample has shape"):
        loss_fn(td)
    with pytest.raises(ValueError, match="num_layers"):
        ConditionalMLP(2, 2, num_actions=3, cond_dim=1, num_layers=0)
    with pytest.raises(ValueError, match="reduction"):
        DiffusionLoss(denoiser, reduction="max")


def test_networks_accept_leading_batch_dims_and_normalise_in_data_units():
    generator = Generator(2, 3, 4, hidden_dim=8)
    cond, action, noise = torch.randn(2, 5, 3), torch.randint(4, (2, 5)), torch.randn(2, 5, 2)
    out = generator(cond, action, noise)
    torch.testing.assert_close(out.reshape(10, 2), generator(cond.reshape(10, 3), action.reshape(10), noise.reshape(10, 2)))
    # the normaliser shifts outputs to data units: same standardised output, data-unit offset
    shifted = Generator(2, 3, 4, hidden_dim=8)
    shifted.load_state_dict(generator.state_dict())
    shifted.sample_normalizer.loc.fill_(100.0)
    torch.testing.assert_close(shifted(cond, action, noise), out + 100.0)
    norm = FeatureNormalizer(2).fit(torch.tensor([[1.0, 3.0], [3.0, 3.0]]))
    assert norm.loc.tolist() == [2.0, 3.0] and norm.scale.tolist() == [1.0, 1.0]
    state = Generator(2, 3, 4, hidden_dim=8).state_dict()
    assert "sample_normalizer.loc" in state and "cond_normalizer.scale" in state


def test_likelihood_fourier_features_keep_the_pairwise_contract_and_travel_in_the_state_dict():
    torch.manual_seed(0)
    lik = LikelihoodModel(2, 3, 4, hidden_dim=16, fourier_features=8)
    s, a, o = torch.randn(5, 2), torch.randint(3, (5,)), torch.randn(7, 4)
    logits = lik.pairwise_logits(s, a, o)
    assert logits.shape == (5, 7)
    torch.testing.assert_close(logits[:, :5].diagonal(), lik(s, a, o[:5]), atol=1e-5, rtol=1e-5)
    # the frequencies are fixed buffers: a fresh model with the same kwargs and state_dict agrees
    assert {"state_frequencies", "observation_frequencies"} <= set(lik.state_dict())
    copy = LikelihoodModel(2, 3, 4, hidden_dim=16, fourier_features=8)
    copy.load_state_dict(lik.state_dict())
    torch.testing.assert_close(copy.pairwise_logits(s, a, o), logits)
    # without them the model (and its state_dict) is the plain one
    assert not any("frequencies" in key for key in LikelihoodModel(2, 3, 4, hidden_dim=16).state_dict())
    with pytest.raises(ValueError, match="fourier_features"):
        LikelihoodModel(2, 3, 4, fourier_features=-1)


@pytest.mark.parametrize("cls", [Denoiser, Generator])
def test_sampler_condition_fourier_features_widen_the_first_layer_and_travel_in_the_state_dict(cls):
    torch.manual_seed(0)
    net = cls(2, 3, 4, hidden_dim=16, cond_fourier_features=8)
    assert net.net.cond_dim == 3 + 2 * 8 and net.cond_frequencies.shape == (3, 8)
    cond, action, x, t = torch.randn(5, 3), torch.randint(4, (5,)), torch.randn(5, 2), torch.rand(5)
    out = net(x, t, cond, action) if cls is Denoiser else net(cond, action, x)
    copy = cls(2, 3, 4, hidden_dim=16, cond_fourier_features=8)
    copy.load_state_dict(net.state_dict())
    torch.testing.assert_close(copy(x, t, cond, action) if cls is Denoiser else copy(cond, action, x), out)
    assert not any("frequencies" in key for key in cls(2, 3, 4, hidden_dim=16).state_dict())
    with pytest.raises(ValueError, match="cond_fourier_features"):
        cls(2, 3, 4, cond_fourier_features=-1)


def _band_error(cond_fourier_features: int) -> float:
    """Fit a Generator to a move that a wall blocks in a 3 %-wide band of its condition."""
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    cond = torch.rand(4096, 1, generator=g)
    band = (cond - 0.5).abs() < 0.015
    target = torch.where(band, 0.0, 1.0)
    net = Generator(1, 1, 1, hidden_dim=32, num_layers=2, cond_fourier_features=cond_fourier_features)
    net.fit_normalization(target, cond)
    optimizer = torch.optim.Adam(net.parameters(), lr=3e-3)
    action, noise = torch.zeros(256, dtype=torch.long), torch.zeros(256, 1)
    for _ in range(600):
        idx = torch.randint(4096, (256,), generator=g)
        loss = (net(cond[idx], action, noise) - target[idx]).pow(2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        pred = net(cond, torch.zeros(4096, dtype=torch.long), torch.zeros(4096, 1))
    return float((pred - target)[band].abs().mean())


def test_condition_fourier_features_resolve_a_wall_that_a_plain_mlp_blurs():
    # Why the samplers have them: near a wall f_T is a step function of the state. Measured:
    # mean error inside the band 0.57 without, 0.08 with 16 features.
    plain, fourier = _band_error(0), _band_error(16)
    assert plain > 0.4
    assert fourier < 0.25 and fourier < 0.4 * plain
