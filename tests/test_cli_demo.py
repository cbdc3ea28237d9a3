"""``voila demo``: fixed-iteration episodes print the same lines on every run."""
import argparse
import re

import pytest

from torchrl_voila.cli import demo
from torchrl_voila.cli.main import main


def _args(*argv):
    parser = argparse.ArgumentParser()
    demo.configure(parser)
    return parser.parse_args(list(argv))


def test_demo_is_reproducible_and_reports_each_episode(capsys):
    argv = ("--problem", "tiger", "--num-iterations", "1", "--episodes", "2", "--seed", "3")
    outputs = []
    for _ in range(2):
        assert demo.run(_args(*argv)) == 0
        outputs.append(capsys.readouterr().out)
    strip_times = [re.sub(r"\(\d+\.\d s\)", "", out) for out in outputs]
    assert strip_times[0] == strip_times[1]
    lines = outputs[0].splitlines()
    assert lines[0] == "tiger with vopp (1 iterations/step):"
    assert [line.split(":")[0].strip() for line in lines[1:3]] == ["episode seed 3", "episode seed 4"]
    returns = [float(re.search(r"return (-?\d+\.\d+)", line).group(1)) for line in lines[1:3]]
    mean = float(re.match(r"mean discounted return (-?\d+\.\d+), \d/2 successes$", lines[3]).group(1))
    assert abs(mean - sum(returns) / 2) <= 0.01  # the printed returns are rounded


@pytest.mark.parametrize(
    "argv, message",
    [
        (("--episodes", "0"), "--episodes"),
        (("--num-iterations", "0"), "--num-iterations"),
        (("--planner", "random", "--num-iterations", "2"), "--budget"),
        (("--budget", "inf"), "--budget must be positive seconds per step, at most MAX_TIME_BUDGET = 60"),
        (("--budget", "1e9"), "--budget must be positive seconds per step"),
    ],
)
def test_demo_bad_arguments_are_named(argv, message, capsys):
    with pytest.raises(ValueError, match=message):
        demo.run(_args(*argv))
    assert main(["demo", *argv]) == 2  # through `voila`: one line on stderr
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("voila demo: ") and message in line


def test_budget_and_iterations_are_exclusive():
    with pytest.raises(SystemExit):
        _args("--budget", "0.1", "--num-iterations", "3")
