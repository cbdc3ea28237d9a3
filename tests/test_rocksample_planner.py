"""RockSample(7, 8)'s CPU planner settings (docs/results.md 'RockSample(7, 8) toward 18 / 20')."""
import torch

from torchrl_voila.envs.problems import RockSample
from torchrl_voila.planners import VOPPPlanner
from torchrl_voila.planners.vopp import default_config, plan
from torchrl_voila.planners.vopp.search import root_edge_table


def test_rocksample_7_8_plans_with_common_particles_on_the_cpu():
    config = default_config(RockSample(7, 8), "cpu")
    assert config.common_particles and config.root_uniform_share == 0.0
    assert (config.final_action, config.leaf_bound, config.value_backup) == ("psi", "model", "soft")
    assert VOPPPlanner(RockSample(7, 8), num_particles=100).config.common_particles
    # Measured on (7, 8) only; the CUDA settings are the paper's.
    assert not default_config(RockSample(5, 4), "cpu").common_particles
    assert not default_config(RockSample(7, 8), "cuda").common_particles


def root_visits(model, config):
    belief = model.initial_belief(2000).unsqueeze(0)
    _, _, tree = plan(model, belief, config, generator=torch.Generator().manual_seed(0), return_tree=True,
                      num_iterations=1, time_budget=None)
    table = root_edge_table(tree)[0]
    return torch.where(table >= 0, tree.edge_visits[table.clamp(min=0)], 0.0)


def test_the_first_iteration_shares_the_root_simulations_out_evenly():
    """At the initial belief the root policy is uniform: with common particles each of the 13
    actions gets 1,000 / 13 simulations to within one (systematic sampling), without them the
    counts are a multinomial draw."""
    model = RockSample(7, 8)
    config = default_config(model, "cpu")
    shared = root_visits(model, config)
    assert shared.sum() == 1000 and set(shared.tolist()) <= {76.0, 77.0}
    drawn = root_visits(model, config.replace(common_particles=False))
    assert drawn.sum() == 1000 and (drawn.max() - drawn.min()) > 5
