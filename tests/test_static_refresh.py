"""ParticleFilter(static_refresh=eps): a share of the particles get their static leaves redrawn
from the initial belief before each propagation, so a static value resampling dropped can return."""
from __future__ import annotations

import pytest
import torch

from torchrl_voila.envs.problems import MARS, Tiger
from torchrl_voila.envs.problems.mars import EAST, NONE
from torchrl_voila.envs.problems.navigation import Navigation
from torchrl_voila.modules.particle_filter import ParticleFilter


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def _mars_beliefs(rows=3, particles=40):
    """A belief under tasks A and a second set of tasks B whose rocks differ from A's in every row."""
    model = MARS(seed=0)
    task_a, task_b = model.sample_task(rows, generator=_gen(1)), model.sample_task(rows, generator=_gen(2))
    assert bool((task_a["rock_positions"] != task_b["rock_positions"]).any(-1).any(-1).all())
    return model, model.initial_belief(particles, task=task_a, generator=_gen(3)), task_b


def _moved(before, after, key):
    """``bool[B, P]``: the particles whose ``key`` leaf differs."""
    diff = before["state", key] != after["state", key]
    return diff.reshape(*diff.shape[:2], -1).any(-1)


@pytest.mark.parametrize("eps, k", [(0.1, 4), (0.25, 10), (0.02, 1)])
def test_refresh_redraws_only_static_leaves_at_the_share(eps, k):
    model, belief, task_b = _mars_beliefs()
    pf = ParticleFilter(model, static_refresh=eps)
    assert pf.static_keys == ("rock_x", "rock_y")
    out = pf.refresh_static(belief, task=task_b, generator=_gen())
    # exactly round(eps * P) particles per row now hold task B's rocks, the others A's
    changed = _moved(belief, out, "rock_x") | _moved(belief, out, "rock_y")
    assert changed.sum(-1).tolist() == [k, k, k]
    rock_b = task_b["rock_positions"]  # [B, m, 2]
    assert torch.equal(out["state", "rock_x"][changed], rock_b[..., 0].unsqueeze(1).expand(-1, 40, -1)[changed].to(torch.int16))
    assert torch.equal(out["state", "rock_y"][changed], rock_b[..., 1].unsqueeze(1).expand(-1, 40, -1)[changed].to(torch.int16))
    # every dynamic leaf bitwise unchanged; the input belief untouched
    for key in ("agent_x", "agent_y", "last_action", "rock_good"):
        assert torch.equal(out["state", key], belief["state", key])
    assert not (_moved(belief, belief.clone(), "rock_x")).any()


def test_refresh_without_task_draws_one_task_per_particle():
    model, belief, _ = _mars_beliefs(rows=2)
    out = ParticleFilter(model, static_refresh=0.25).refresh_static(belief, generator=_gen())
    changed = _moved(belief, out, "rock_x") | _moved(belief, out, "rock_y")
    assert changed.sum(-1).tolist() == [10, 10]
    layouts = torch.stack([out["state", "rock_x"][changed], out["state", "rock_y"][changed]], -1)  # [20, m, 2]
    assert len({tuple(x.flatten().tolist()) for x in layouts}) == 20  # 20 distinct prior layouts


def test_refresh_is_deterministic_given_the_generator():
    model, belief, task_b = _mars_beliefs()
    pf = ParticleFilter(model, static_refresh=0.1)
    one, two = (pf.refresh_static(belief, task=task_b, generator=_gen(7)) for _ in range(2))
    assert torch.equal(one["state", "rock_x"], two["state", "rock_x"])
    other = pf.refresh_static(belief, task=task_b, generator=_gen(8))
    assert not torch.equal(one["state", "rock_x"], other["state", "rock_x"])  # the choice follows the generator


def test_zero_share_is_bitwise_the_plain_filter():
    model, belief, task_b = _mars_beliefs()
    action = torch.full((3,), EAST * model.num_agent_actions + EAST)
    observation = torch.full((3, 2), NONE)
    outs = []
    for pf in (ParticleFilter(model), ParticleFilter(model, static_refresh=0.0)):
        gen = _gen(5)
        new, ess = pf.update(belief, action, observation, task=task_b, generator=gen)
        outs.append((new, ess, torch.rand(3, generator=gen)))  # the generator consumed alike
    (a, ess_a, r_a), (b, ess_b, r_b) = outs
    for key in a["state"].keys():
        assert torch.equal(a["state", key], b["state", key])
    assert torch.equal(ess_a, ess_b) and torch.equal(r_a, r_b)
    # a share below one particle, or a model with no static leaf, redraws nothing either
    assert ParticleFilter(model, static_refresh=0.01).refresh_static(belief, generator=_gen()) is belief
    tiger = Tiger(seed=0)
    tb = tiger.initial_belief(100).unsqueeze(0)
    assert ParticleFilter(tiger, static_refresh=0.3).refresh_static(tb, generator=_gen()) is tb


def test_refreshed_particles_pass_through_the_update():
    """With weights that cannot tell the layouts apart (a move observes NONE), systematic
    resampling keeps every particle once: the refreshed share reaches the new belief exactly."""
    model, belief, task_b = _mars_beliefs()
    action = torch.full((3,), EAST * model.num_agent_actions + EAST)
    observation = torch.full((3, 2), NONE)
    new, ess = ParticleFilter(model, static_refresh=0.25, rejuvenate=False).update(
        belief, action, observation, task=task_b, generator=_gen())
    assert torch.allclose(ess, torch.full((3,), 40.0))
    on_b = (new["state", "rock_x"] == task_b["rock_positions"][..., 0].unsqueeze(1).to(torch.int16)).all(-1)
    assert on_b.sum(-1).tolist() == [10, 10, 10]


def test_refresh_recomputes_derived_leaves():
    model = Navigation(seed=0)
    task_a, task_b = model.sample_task(2, generator=_gen(1)), model.sample_task(2, generator=_gen(2))
    belief = model.initial_belief(20, task=task_a, generator=_gen(3))
    out = ParticleFilter(model, static_refresh=0.2).refresh_static(belief, task=task_b, generator=_gen())
    changed = _moved(belief, out, "known_obstacles")
    assert changed.sum(-1).tolist() == [4, 4]
    assert torch.equal(out["state", "position"], belief["state", "position"])
    fresh = out["state"][changed]
    again = model.derive_state(fresh.exclude("goal_distance"))
    assert torch.equal(fresh["goal_distance"], again["goal_distance"])
    assert not torch.equal(fresh["goal_distance"], belief["state", "goal_distance"][changed])


def test_share_must_be_in_range():
    with pytest.raises(ValueError, match="static_refresh must be in"):
        ParticleFilter(Tiger(seed=0), static_refresh=1.0)
    with pytest.raises(ValueError, match="static_refresh must be in"):
        ParticleFilter(Tiger(seed=0), static_refresh=-0.1)


def test_the_share_defaults_to_the_models_own():
    model = MARS(seed=0)
    assert ParticleFilter(model).static_refresh == 0.0  # no model declares one: off
    model.static_refresh = 0.05
    assert ParticleFilter(model).static_refresh == 0.05
    assert ParticleFilter(model, static_refresh=0.0).static_refresh == 0.0  # the caller's word wins
    model.static_refresh = 2.0
    with pytest.raises(ValueError, match="static_refresh must be in"):
        ParticleFilter(model)
