"""Motion tables: the ideal arcs by hand, a measured table against a known answer (the base
robot tracks its commands), the quadruped's measured walk, and the oracle's use of them."""
import math

import pytest
import torch

from torchrl_voila.envs.mujoco import COMMAND_NAMES, CommandSet, LeggedNavigation, TargetFinding
from torchrl_voila.envs.mujoco.commands import ARC_LEFT, FORWARD, TURN_LEFT, TURN_RIGHT
from torchrl_voila.envs.mujoco.motion import REST, UNKNOWN, MotionTable, body_motion
from torchrl_voila.envs.mujoco.oracle import OraclePolicy

pytestmark = pytest.mark.usefixtures("one_thread")


def test_ideal_table_holds_the_commands_arcs_by_hand():
    table = MotionTable.ideal(CommandSet(forward_speed=1.0, turn_rate=1.0, decision_time=0.5)).table
    assert table.shape == (len(COMMAND_NAMES) + 1, len(COMMAND_NAMES), 3)  # the last row: from rest
    # arc_left: 0.7 m/s at 0.6 rad/s for 0.5 s, a circle of radius 0.7 / 0.6 through 0.3 rad.
    radius = 0.7 / 0.6
    expected = torch.tensor([radius * math.sin(0.3), radius * (1 - math.cos(0.3)), 0.3])
    assert torch.allclose(table[:, ARC_LEFT], expected.expand(7, 3), atol=1e-6)
    assert torch.allclose(table[FORWARD, FORWARD], torch.tensor([0.5, 0.0, 0.0]))
    assert torch.allclose(table[FORWARD, TURN_RIGHT], torch.tensor([0.0, 0.0, -0.5]))


def test_predict_turns_the_body_frame_motion_into_the_world():
    table = MotionTable(torch.tensor([0.3, 0.1, 0.2]).expand(7, 6, 3))
    xy, yaw = table.predict(torch.tensor([[1.0, 2.0]]), torch.tensor([math.pi / 2]), torch.tensor([FORWARD]))
    # Facing +y, forward 0.3 goes to +y and lateral (left) 0.1 to -x.
    assert torch.allclose(xy, torch.tensor([[0.9, 2.3]]), atol=1e-6)
    assert float(yaw) == pytest.approx(math.pi / 2 + 0.2)
    # body_motion inverts predict.
    assert torch.allclose(body_motion(torch.tensor([[1.0, 2.0]]), torch.tensor([math.pi / 2]), xy, yaw),
                          torch.tensor([[0.3, 0.1, 0.2]]), atol=1e-6)


def test_previous_command_selects_the_row_and_unknown_uses_the_mean():
    values = torch.zeros(7, 6, 3)
    values[:, FORWARD, 0] = torch.arange(7.0)  # forward's distance depends on what came before
    table = MotionTable(values)
    zeros, forward = torch.zeros(1, 2), torch.tensor([FORWARD])
    assert float(table.predict(zeros, torch.zeros(1), forward, torch.tensor([TURN_LEFT]))[0][0, 0]) == TURN_LEFT
    assert float(table.predict(zeros, torch.zeros(1), forward, torch.tensor([REST]))[0][0, 0]) == REST
    # Unknown: the mean over the six commands (not over rest).
    assert float(table.predict(zeros, torch.zeros(1), forward)[0][0, 0]) == pytest.approx(2.5)
    assert float(table.predict(zeros, torch.zeros(1), forward, torch.tensor([UNKNOWN]))[0][0, 0]) == pytest.approx(2.5)


def test_a_bad_table_is_refused():
    with pytest.raises(ValueError, match=r"shape \(7, 6, 3\)"):
        MotionTable(torch.zeros(6, 6, 3))
    with pytest.raises(ValueError, match="finite"):
        MotionTable(torch.full((7, 6, 3), float("nan")))
    with pytest.raises(ValueError, match="spread"):
        MotionTable(torch.zeros(7, 6, 3), spread=-torch.ones(6, 3))


def test_measuring_the_base_robot_finds_its_arcs_and_its_lag():
    # The base tracks a command with a first-order lag (implicit steps of 0.05 s = its time
    # constant): held, a command follows its arc up to the actuation noise (0.05 m/s forward ->
    # about 0.025 m per decision, averaged over 4 robots); after another command it carries a
    # deficit of (change of rate) x 0.05 s, e.g. 2 rad/s x 0.05 s = 0.1 rad of turn_left after turn_right.
    model = LeggedNavigation(wall_config=1, seed=0, num_threads=1)
    measured = MotionTable.measure(model, rollouts=4).table
    ideal = MotionTable.ideal(model.commands).table
    steady = torch.arange(6)
    assert (measured[steady, steady] - ideal[steady, steady]).abs().amax() < 0.04
    lost = float(measured[TURN_LEFT, TURN_LEFT, 2] - measured[TURN_RIGHT, TURN_LEFT, 2])
    assert lost == pytest.approx(2 * model.commands.turn_rate * 0.05, abs=0.03)
    assert torch.equal(MotionTable.measure(model, rollouts=4).table, measured)  # seeded


def test_the_quadrupeds_measured_walk_and_the_oracle_looks_ahead_with_it():
    model = TargetFinding(robot="quadruped", seed=0, num_threads=1)
    policy = OraclePolicy(model)
    table = policy.motion.table
    ideal = MotionTable.ideal(model.commands).table
    # Steady forward walking covers a real distance, and both turns turn their way ...
    assert 0.1 < float(table[FORWARD, FORWARD, 0]) < 0.35
    assert float(table[TURN_LEFT, TURN_LEFT, 2]) > 0.2 and float(table[TURN_RIGHT, TURN_RIGHT, 2]) < -0.2
    assert (table[:, TURN_LEFT, 2] > 0).all() and (table[:, TURN_RIGHT, 2] < 0).all()
    # ... but not along the ideal arcs: that is why the oracle uses the table.
    assert (table - ideal).abs().amax() > 0.1
    # The table is measured once per model.
    assert OraclePolicy(model).motion is policy.motion
    assert OraclePolicy(model, motion="ideal").motion.table.equal(ideal)
    with pytest.raises(ValueError, match="motion must be"):
        OraclePolicy(model, motion="guessed")
