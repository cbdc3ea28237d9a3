"""Episode pictures of the robot problems: the recorder, the strip, `voila bench --render` and
`voila eval --render`."""
import struct

import numpy as np
import pytest
import torch
from torchrl.envs.utils import RandomPolicy

from torchrl_voila.cli.main import main
from torchrl_voila.envs import make
from torchrl_voila.envs.mujoco.episode_picture import EpisodeRecorder, episode_strip

pytestmark = pytest.mark.usefixtures("one_thread")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def png_size(path) -> tuple[int, int]:
    """``(width, height)`` from a PNG's header chunk (it follows the 8-byte signature)."""
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def recorded(problem, steps=3, **kwargs):
    env = make(problem, expose_state=True, seed=0, num_threads=0, **kwargs)
    torch.manual_seed(0)
    recorder = EpisodeRecorder(RandomPolicy(env.action_spec))
    rollout = env.rollout(steps, policy=recorder, break_when_any_done=False)
    return env, recorder, rollout


def test_recorder_keeps_what_the_policy_was_shown():
    env, recorder, rollout = recorded("target_finding")
    assert len(recorder.states) == 3 and len(recorder.observations) == 2  # the reset's placeholder is skipped
    assert torch.equal(torch.stack(recorder.observations), rollout["next", "observation"][:2])
    assert torch.equal(torch.stack([s["position"] for s in recorder.states]), rollout["state", "position"])
    recorder.reset()
    assert recorder.states == [] and recorder.observations == []
    hidden = make("target_finding", seed=0, num_threads=0)
    with pytest.raises(KeyError, match="expose_state=True"):
        hidden.rollout(1, policy=EpisodeRecorder(RandomPolicy(hidden.action_spec)))


def test_strip_shows_the_camera_frames_beside_the_top_view(tmp_path):
    env, recorder, _ = recorded("legged_navigation", wall_config=1)
    path = tmp_path / "strip.png"
    strip = episode_strip(env.model, [*recorder.states, env.true_state], recorder.observations, path=path, size_px=128)
    assert strip.shape == (128, 256, 3) and strip.dtype == np.uint8
    assert path.read_bytes()[:8] == PNG_MAGIC
    # Right half, top left quarter: the first camera frame (of the first step), 32 x 32 upscaled by 2.
    first = recorder.observations[0].permute(1, 2, 0).numpy()
    assert np.array_equal(strip[:64:2, 128:192:2], first)
    assert (strip[:, :128] != 255).any()  # the top view is drawn
    with pytest.raises(TypeError, match="robot problems"):
        episode_strip(make("tiger").model, [], [])
    with pytest.raises(ValueError, match="at most T observations"):
        episode_strip(env.model, recorder.states[:1], recorder.observations)


def test_bench_render_writes_a_strip_per_cell_and_refuses_other_problems(tmp_path, capsys):
    out = tmp_path / "bench"
    status = main(["bench", "--problem", "target_finding", "--planner", "random", "--budget", "0.01",
                   "--episodes", "1", "--max-steps", "2", "--out", str(out), "--no-progress", "--render",
                   "--problem-kwargs", "num_threads=0"])
    assert status == 0
    assert png_size(out / "episode_random_0.01s.png") == (512, 256)  # top view beside the lidar scan
    capsys.readouterr()
    status = main(["bench", "--problem", "tiger", "--planner", "random", "--episodes", "1",
                   "--out", str(tmp_path / "tiger"), "--no-progress", "--render"])
    assert status == 2
    assert "--render draws the MuJoCo robot problems" in capsys.readouterr().err


@pytest.mark.filterwarnings("ignore:ParticleFilter.*particle depletion")  # an untrained model
def test_eval_render_writes_the_first_episode_strip(tmp_path):
    # An untrained tiny learned model of TargetFinding: eval plays one 2-step episode with it,
    # then --render replays that episode and draws it.
    from torchrl_voila.data.codec import SpecCodec, state_codecs
    from torchrl_voila.envs import LearnedPOMDPModel
    from torchrl_voila.envs.mujoco import TargetFinding
    from torchrl_voila.modules import Generator, LikelihoodModel

    problem = {"name": "target_finding", "kwargs": {"max_episode_steps": 2, "num_threads": 0}}
    task = TargetFinding(seed=0, **problem["kwargs"])
    codecs, obs_dim = state_codecs(task), SpecCodec(task.observation_spec).dim
    tiny = dict(hidden_dim=8, num_layers=1, num_actions=task.num_actions)
    kwargs = {
        "transition_generator": dict(sample_dim=codecs.target.dim, cond_dim=codecs.input.dim, **tiny),
        "observation_generator": dict(sample_dim=obs_dim, cond_dim=codecs.input.dim, **tiny),
        "likelihood": dict(state_dim=codecs.input.dim, obs_dim=obs_dim, **tiny),
    }
    torch.manual_seed(0)
    model = LearnedPOMDPModel(task, Generator(**kwargs["transition_generator"]), Generator(**kwargs["observation_generator"]),
                              LikelihoodModel(**kwargs["likelihood"]), network_kwargs=kwargs, problem=problem)
    path = tmp_path / "learned_model.pt"
    model.save(path)
    picture = tmp_path / "pictures" / "episode.png"
    status = main(["eval", "--run", str(path), "--episodes", "1", "--budget", "1", "--num-iterations", "1",
                   "--num-particles", "8", "--num-simulations", "4", "--no-progress", "--out", str(tmp_path / "eval.json"),
                   "--render", str(picture)])
    assert status == 0
    assert png_size(picture) == (512, 256)
