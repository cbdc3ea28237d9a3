"""Tiger: listen noise, rewards, reset after opening, and the particle filter vs the exact posterior."""
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_voila.envs import make
from torchrl_voila.envs.problems import Tiger
from torchrl_voila.envs.problems.tiger import LISTEN, OPEN_LEFT, OPEN_RIGHT
from torchrl_voila.modules import ParticleFilter

HEAR_LEFT, HEAR_RIGHT = 0, 1
NUM_SAMPLES = 100_000


def step(model, tiger, action, generator=None):
    n = tiger.shape[0]
    td = TensorDict(
        {"state": {"tiger": tiger}, "action": torch.as_tensor(action).expand(n).long()}, batch_size=[n]
    )
    return model.step(td, generator=generator)["next"]


def binomial_tolerance(p, n, sigmas=5.0):
    return sigmas * math.sqrt(p * (1 - p) / n)


@pytest.mark.parametrize("side", [0, 1])
def test_listen_accuracy(side):
    model = Tiger(seed=0)
    out = step(model, torch.full((NUM_SAMPLES,), side), LISTEN)
    accuracy = (out["observation"] == side).float().mean().item()
    assert abs(accuracy - 0.85) < binomial_tolerance(0.85, NUM_SAMPLES)
    assert (out["state", "tiger"] == side).all()  # listening does not move the tiger
    assert (out["reward"] == -1).all() and not out["terminated"].any()


def test_rewards():
    model = Tiger()
    tiger = torch.tensor([0, 0, 0, 1, 1, 1])
    action = torch.tensor([LISTEN, OPEN_LEFT, OPEN_RIGHT, LISTEN, OPEN_LEFT, OPEN_RIGHT])
    td = TensorDict({"state": {"tiger": tiger}, "action": action}, batch_size=[6])
    out = model.step(td)["next"]
    assert out["reward"].tolist() == [-1.0, -100.0, 10.0, -1.0, 10.0, -100.0]
    assert out["reward"].dtype == torch.float32
    assert not out["terminated"].any()  # opening resets the problem, it does not end it


@pytest.mark.parametrize("action", [OPEN_LEFT, OPEN_RIGHT])
def test_reset_after_open_is_uniform_and_independent(action):
    model = Tiger(seed=1)
    tiger = torch.arange(NUM_SAMPLES) % 2
    out = step(model, tiger, action)
    nxt, obs = out["state", "tiger"], out["observation"]
    tol = binomial_tolerance(0.5, NUM_SAMPLES // 2)
    for side in (0, 1):  # the new position does not depend on the old one
        assert abs((nxt[tiger == side] == 0).float().mean().item() - 0.5) < tol
    # The observation after opening is a coin flip, independent of the new tiger.
    assert abs((obs == nxt).float().mean().item() - 0.5) < binomial_tolerance(0.5, NUM_SAMPLES)
    assert abs((obs == 0).float().mean().item() - 0.5) < binomial_tolerance(0.5, NUM_SAMPLES)


def test_observation_log_prob_is_exact():
    model = Tiger()
    tiger = torch.tensor([0, 0, 1, 1, 0, 1])
    action = torch.tensor([LISTEN, LISTEN, LISTEN, LISTEN, OPEN_LEFT, OPEN_RIGHT])
    obs = torch.tensor([0, 1, 0, 1, 1, 0])
    expected = torch.tensor([0.85, 0.15, 0.15, 0.85, 0.5, 0.5]).log()
    torch.testing.assert_close(model.observation_log_prob(TensorDict({"tiger": tiger}, [6]), action, obs), expected)


def test_constructor_checks_and_specs():
    with pytest.raises(ValueError, match="listen_accuracy"):
        Tiger(listen_accuracy=1.5)
    check_env_specs(make("tiger", batch_size=[4], seed=0, expose_state=True))
    assert Tiger().num_observation_keys == 2


# ---------------------------------------------------------------------- particle filter vs Bayes
def analytic_posterior_left(hear_left: int, hear_right: int, accuracy: float = 0.85) -> float:
    """Exact P(tiger left | observations) after listening, from the uniform prior."""
    left = accuracy**hear_left * (1 - accuracy) ** hear_right
    right = (1 - accuracy) ** hear_left * accuracy**hear_right
    return left / (left + right)


def filter_standard_error(observations, num_particles, accuracy=0.85):
    """Delta-method standard error of the filtered P(left).

    With two particle types the weighting step is exact (it maps the particle fraction p to
    the Bayes update f(p)); the error comes only from sampling the initial belief and from each
    resampling, each adding at most the multinomial variance p(1-p)/P (systematic resampling
    adds less). Earlier errors propagate through f'(p) = L_left L_right / (p L_left + (1-p) L_right)^2.
    """
    p, variance = 0.5, 0.25 / num_particles
    for obs in observations:
        l_left = accuracy if obs == HEAR_LEFT else 1 - accuracy
        l_right = 1 - l_left
        evidence = p * l_left + (1 - p) * l_right
        derivative = l_left * l_right / evidence**2
        p = p * l_left / evidence
        variance = derivative**2 * variance + p * (1 - p) / num_particles
    return math.sqrt(variance)


@pytest.mark.parametrize("resampling", ["systematic", "multinomial"])
def test_particle_filter_converges_to_the_analytic_posterior(resampling):
    model = Tiger(seed=0)
    pf = ParticleFilter(model, resampling=resampling)
    num_particles = NUM_SAMPLES
    L, R = HEAR_LEFT, HEAR_RIGHT
    sequences = [[L, L, R], [L, L, L, R], [R, R, R, R], [L, R, L, R, R]]  # one belief row each
    belief = model.initial_belief(num_particles, task=model.sample_task(len(sequences)))
    gen = torch.Generator().manual_seed(7)
    for t in range(max(map(len, sequences))):
        rows = [i for i, seq in enumerate(sequences) if t < len(seq)]
        obs = torch.tensor([sequences[i][t] for i in rows])
        listen = torch.full((len(rows),), LISTEN)
        new, ess = pf.update(belief[rows], listen, obs, generator=gen)
        assert (ess > 0).all() and (ess <= num_particles + 1e-3).all()
        belief[rows] = new
    for i, seq in enumerate(sequences):
        estimate = (belief[i]["state", "tiger"] == 0).float().mean().item()
        exact = analytic_posterior_left(seq.count(L), seq.count(R))
        tolerance = 5 * filter_standard_error(seq, num_particles)
        assert abs(estimate - exact) < tolerance, (seq, estimate, exact, tolerance)
    assert pf.num_depleted == 0


def test_particle_filter_after_open_returns_to_uniform():
    model = Tiger(seed=0)
    pf = ParticleFilter(model)
    gen = torch.Generator().manual_seed(0)
    belief = model.initial_belief(NUM_SAMPLES).unsqueeze(0)
    for _ in range(3):
        belief, _ = pf.update(belief, torch.tensor([LISTEN]), torch.tensor([HEAR_LEFT]), generator=gen)
    assert (belief["state", "tiger"] == 0).float().mean() > 0.95
    belief, _ = pf.update(belief, torch.tensor([OPEN_RIGHT]), torch.tensor([HEAR_LEFT]), generator=gen)
    p_left = (belief["state", "tiger"] == 0).float().mean().item()
    assert abs(p_left - 0.5) < 5 * math.sqrt(0.5 / NUM_SAMPLES)  # new draw + one resampling
