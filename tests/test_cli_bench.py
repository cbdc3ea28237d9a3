"""``voila bench``: a tiny Tiger run writes JSON, a table and a PNG; bad input fails early."""
from __future__ import annotations

import json

import pytest

from torchrl_voila.cli.main import main

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_tiny_bench_writes_json_table_and_plot(tmp_path, capsys):
    out = tmp_path / "bench"
    status = main([
        "bench", "--problem", "tiger", "--planner", "random", "pomcp", "--budget", "0.01",
        "--episodes", "3", "--out", str(out), "--no-progress", "--planner-kwargs", "num_particles=200",
    ])
    assert status == 0
    printed = capsys.readouterr().out
    assert "| Planner | 0.01 s |" in printed
    assert "| random |" in printed and "| pomcp |" in printed

    report = json.loads((out / "results.json").read_text())
    assert report["config"]["problem"] == "tiger" and report["config"]["budgets"] == [0.01]
    cells = {(c["planner"], c["budget"]): c for c in report["cells"]}
    assert set(cells) == {("random", 0.01), ("pomcp", 0.01)}
    for cell in cells.values():
        assert [e["seed"] for e in cell["episodes"]] == [0, 1, 2]
        assert all(e["num_steps"] == 100 for e in cell["episodes"])  # Tiger never terminates
        mean = sum(e["discounted_return"] for e in cell["episodes"]) / 3
        assert cell["summary"]["mean_return"] == pytest.approx(mean)
    assert cells[("random", 0.01)]["budget_independent"]
    assert (out / "table.md").read_text().count("| pomcp |") == 2  # return and success tables
    assert (out / "return_vs_budget.png").read_bytes()[:8] == PNG_MAGIC
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]  # no temp file left


def test_planner_kwargs_reach_one_planner(tmp_path, capsys):
    out = tmp_path / "b"
    status = main([
        "bench", "--problem", "tiger", "--planner", "pomcp", "--budget", "0.5", "--episodes", "1",
        "--max-steps", "2", "--planner-kwargs", "num_particles=50", "pomcp.num_simulations=7",
        "--problem-kwargs", "discount=0.9", "--out", str(out), "--no-progress",
    ])
    assert status == 0
    report = json.loads((out / "results.json").read_text())
    assert report["config"]["planner_kwargs"] == {"pomcp": {"num_particles": 50, "num_simulations": 7}}
    assert report["config"]["discount"] == 0.9
    (episode,) = report["cells"][0]["episodes"]
    assert episode["num_steps"] == 2


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--problem", "nope"], "unknown problem 'nope'"),
        (["--problem", "tiger", "--planner", "mcts"], "unknown planner 'mcts'"),
        (["--problem", "tiger", "--budget", "0"], "--budget"),
        (["--problem", "tiger", "--problem-kwargs", "discount"], "KEY=VALUE"),
        (["--problem", "tiger", "--problem-kwargs", "size=3"], "size"),
        (["--problem", "tiger", "--planner-kwargs", "vopp.eta=2"], "'vopp' is not one of the planners"),
    ],
)
def test_bad_input_fails_before_running(tmp_path, capsys, argv, message):
    out = tmp_path / "never"
    full = ["bench", *argv, "--out", str(out), "--no-progress"]
    if "--planner" not in argv:
        full += ["--planner", "random"]
    status = main(full)
    assert status == 2
    captured = capsys.readouterr()
    (line,) = captured.err.splitlines()  # one line, on stderr
    assert line.startswith("voila bench: ") and message in line
    assert captured.out == ""
    assert not out.exists()
