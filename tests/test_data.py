"""Offline data collection: reload fidelity, resume, crash safety, codecs."""
from __future__ import annotations

import json
import shutil

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded

from torchrl_voila.data import (
    SpecCodec,
    TransitionDataError,
    collect_transitions,
    flatten_transitions,
    load_transitions,
    read_manifest,
)
from torchrl_voila.data import collection
from torchrl_voila.envs import make_model

SMALL = dict(envs_per_worker=8, frames_per_batch=128, progress=False, verbose=False)


@pytest.fixture
def written_chunks(monkeypatch):
    """Spy on the chunks handed to disk: the tensors the collector produced, before any I/O."""
    chunks = []
    original = collection._write_chunk

    def spy(out_dir, index, data):
        chunks.append(data.clone())
        return original(out_dir, index, data)

    monkeypatch.setattr(collection, "_write_chunk", spy)
    return chunks


def _data(folder) -> TensorDict:
    return load_transitions(folder)[:].exclude("index").to_tensordict()


def _assert_same(a: TensorDict, b: TensorDict) -> None:
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key


def test_collect_then_reload_gives_identical_tensors(tmp_path, written_chunks):
    summary = collect_transitions("floor_positioning", 500, tmp_path / "ds", seed=3, **SMALL)
    produced = torch.cat(written_chunks)
    assert produced.batch_size == (500,)
    loaded = _data(tmp_path / "ds")
    _assert_same(produced, loaded)
    # true states are recorded next to the observations
    assert loaded["state", "position"].shape == (500, 2)
    assert loaded["next", "observation"].shape == (500, 4)
    assert summary["num_transitions"] == 500
    assert summary["num_chunks"] == 4  # 3 full batches of 128 + the trimmed rest
    assert summary["keys"]["next/state/position"] == {"shape": [2], "dtype": "float32"}
    on_disk = json.loads((tmp_path / "ds" / "summary.json").read_text())
    assert on_disk == summary


def test_collection_is_deterministic_and_seeded(tmp_path):
    collect_transitions("floor_positioning", 256, tmp_path / "a", seed=1, **SMALL)
    collect_transitions("floor_positioning", 256, tmp_path / "b", seed=1, **SMALL)
    collect_transitions("floor_positioning", 256, tmp_path / "c", seed=2, **SMALL)
    a, b, c = (_data(tmp_path / name) for name in "abc")
    _assert_same(a, b)
    assert not torch.equal(a["action"], c["action"])


def test_recorded_transitions_follow_the_true_model(tmp_path):
    collect_transitions("floor_positioning", 400, tmp_path / "ds", **SMALL)
    data = _data(tmp_path / "ds")
    model = make_model("floor_positioning")
    # FloorPositioning moves deterministically: the recorded s' is the model's s'
    replay = model.step(data.select("state", "action").clone())["next"]
    assert torch.equal(replay["state", "position"], data["next", "state", "position"])
    reward, terminated = model.reward_and_termination(data["state"], data["action"], data["next", "state"])
    assert torch.equal(reward, data["next", "reward"].squeeze(-1))
    assert torch.equal(terminated, data["next", "terminated"].squeeze(-1))
    noise = data["next", "observation"] - model.wall_distances(data["next", "state", "position"])
    assert noise.abs().max() < 6 * model.observation_noise
    # consecutive rows of one trajectory chain: s_{t+1} = s'_t
    same = (data["traj_id"][1:] == data["traj_id"][:-1]) & ~data["next", "done"][:-1].squeeze(-1)
    assert same.sum() > 300
    assert torch.equal(data["state", "position"][1:][same], data["next", "state", "position"][:-1][same])
    summary = json.loads((tmp_path / "ds" / "summary.json").read_text())
    assert summary["num_episodes"] == data["traj_id"].unique().numel()
    assert summary["num_terminated"] == int(data["next", "terminated"].sum())


def test_resume_appends_only_the_missing_transitions(tmp_path, written_chunks):
    folder = tmp_path / "ds"
    collect_transitions("floor_positioning", 300, folder, **SMALL)
    first = _data(folder)
    written_chunks.clear()
    summary = collect_transitions("floor_positioning", 500, folder, **SMALL)
    assert sum(c.batch_size[0] for c in written_chunks) == 200
    data = _data(folder)
    assert data.batch_size == (500,)
    _assert_same(data[:300], first)
    _assert_same(data[300:], torch.cat(written_chunks))
    assert summary["num_segments"] == 2
    # the new segment starts new episodes with new ids
    assert set(data["traj_id"][300:].tolist()).isdisjoint(first["traj_id"].tolist())
    assert bool(data["is_init"][300].all())
    # nothing left to do: at or below the committed count nothing is collected
    written_chunks.clear()
    collect_transitions("floor_positioning", 500, folder, **SMALL)
    collect_transitions("floor_positioning", 400, folder, **SMALL)
    assert written_chunks == []
    assert read_manifest(folder)["num_transitions"] == 500


def test_crash_mid_batch_leaves_a_consistent_resumable_data_set(tmp_path, monkeypatch):
    folder = tmp_path / "ds"
    original = collection._write_chunk
    calls = []

    def crashing(out_dir, index, data):
        calls.append(index)
        if index == 2:  # die half-way through writing the third chunk
            partial = out_dir / collection.CHUNKS / ".tmp-chunk-000002-crash"
            data[:10].memmap(prefix=partial)
            raise KeyboardInterrupt("simulated crash")
        return original(out_dir, index, data)

    monkeypatch.setattr(collection, "_write_chunk", crashing)
    with pytest.raises(KeyboardInterrupt):
        collect_transitions("floor_positioning", 500, folder, **SMALL)
    assert read_manifest(folder)["num_transitions"] == 256
    assert len(load_transitions(folder)) == 256
    monkeypatch.setattr(collection, "_write_chunk", original)
    collect_transitions("floor_positioning", 500, folder, **SMALL)
    assert len(load_transitions(folder)) == 500
    leftovers = sorted(p.name for p in (folder / collection.CHUNKS).iterdir())
    assert leftovers == [f"chunk-{i:06d}" for i in range(len(read_manifest(folder)["chunks"]))]


def test_incompatible_or_damaged_data_sets_give_clear_errors(tmp_path):
    folder = tmp_path / "ds"
    collect_transitions("floor_positioning", 128, folder, **SMALL)
    with pytest.raises(TransitionDataError, match="seed=0.*seed=5"):
        collect_transitions("floor_positioning", 256, folder, seed=5, **SMALL)
    with pytest.raises(TransitionDataError, match="problem_kwargs"):
        collect_transitions("floor_positioning", 256, folder, problem_kwargs={"step_size": 0.1}, **SMALL)
    with pytest.raises(TransitionDataError, match="does not exist"):
        load_transitions(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="num_transitions"):
        collect_transitions("floor_positioning", 0, tmp_path / "x", **SMALL)
    with pytest.raises(KeyError, match="unknown problem"):
        collect_transitions("nope", 10, tmp_path / "y", **SMALL)

    broken = tmp_path / "broken"
    shutil.copytree(folder, broken)
    shutil.rmtree(broken / "chunks" / "chunk-000000")
    with pytest.raises(TransitionDataError, match="chunk-000000"):
        load_transitions(broken)
    (broken / "manifest.json").write_text('{"format": "torchrl_voila.transi')  # truncated
    with pytest.raises(TransitionDataError, match="corrupt data set manifest .*manifest.json"):
        load_transitions(broken)


def test_load_transitions_buffer_samples_with_its_generator(tmp_path):
    collect_transitions("floor_positioning", 128, tmp_path / "ds", **SMALL)
    draws = []
    for _ in range(2):
        buffer = load_transitions(tmp_path / "ds", batch_size=16, generator=torch.Generator().manual_seed(7))
        draws.append(buffer.sample()["index"])
    assert draws[0].shape == (16,)
    assert torch.equal(draws[0], draws[1])


@pytest.mark.slow
def test_multi_worker_collection(tmp_path):
    summary = collect_transitions(
        "floor_positioning", 256, tmp_path / "ds", num_workers=2, envs_per_worker=4, frames_per_batch=64,
        progress=False, verbose=False, collection_kwargs={},  # the task's start: no episode ends this soon
    )
    data = _data(tmp_path / "ds")
    assert data.batch_size == (256,) and summary["num_workers"] == 2
    # the workers' episodes are distinct trajectories
    assert data["traj_id"].unique().numel() == 8


# ---------------------------------------------------------------------------- codec
def test_spec_codec_round_trip_nested_and_projection():
    spec = Composite(
        position=Bounded(low=torch.zeros(2), high=torch.tensor([2.0, 1.0]), shape=(2,)),
        inner=Composite(grid=Unbounded(shape=(2, 3)), cell=Categorical(5, shape=())),
    )
    codec = SpecCodec(spec)
    assert codec.dim == 2 + 6 + 1
    state = spec.rand((7,))
    back = codec.decode(codec.encode(state))
    for key in spec.keys(True, True):
        assert torch.equal(back[key], state[key]) and back[key].dtype == state[key].dtype
    # out-of-space vectors are projected into the spec and integer leaves are rounded
    vec = codec.encode(state)
    vec[:, 0], vec[:, 1], vec[:, -1] = -3.0, 9.0, 7.6
    projected = codec.decode(vec)
    assert torch.all(projected["position"][:, 0] == 0.0) and torch.all(projected["position"][:, 1] == 1.0)
    assert torch.all(projected["inner", "cell"] == 4)
    assert spec.is_in(projected[0])


def test_spec_codec_errors_and_tensor_specs():
    codec = SpecCodec(Unbounded(shape=(4,)))
    x = torch.randn(3, 5, 4)
    assert torch.equal(codec.decode(codec.encode(x)), x)
    with pytest.raises(ValueError, match="expected"):
        codec.encode(torch.randn(3, 5))
    with pytest.raises(ValueError, match="last dim"):
        codec.decode(torch.randn(3, 2))
    state_codec = SpecCodec(Composite(position=Unbounded(shape=(2,))))
    with pytest.raises(KeyError, match="position"):
        state_codec.encode(TensorDict({"velocity": torch.zeros(3, 2)}, [3]))


def test_flatten_transitions_builds_learning_tuples(tmp_path):
    collect_transitions("floor_positioning", 128, tmp_path / "ds", **SMALL)
    model = make_model("floor_positioning")
    data = _data(tmp_path / "ds")
    flat = flatten_transitions(data, SpecCodec(model.state_spec), SpecCodec(model.observation_spec))
    assert flat["state"].shape == (128, 2) and flat["next_state"].shape == (128, 2)
    assert flat["observation"].shape == (128, 4) and flat["action"].dtype == torch.int64
    assert torch.equal(flat["next_state"], data["next", "state", "position"])
    assert torch.equal(flat["observation"], data["next", "observation"])


def test_codec_encodes_an_empty_batch():
    """VOPP's widening may hand the learned likelihood zero simulations in a level."""
    from torchrl_voila.data import SpecCodec
    from torchrl_voila.envs import make_model

    model = make_model("floor_positioning")
    assert SpecCodec(model.observation_spec).encode(torch.zeros(0, 4)).shape == (0, 4)
    assert SpecCodec(model.state_spec).encode(model.initial_belief(3)["state"][:0]).shape == (0, 2)


def _start_x(folder) -> torch.Tensor:
    """x of each episode's first recorded state."""
    data = _data(folder)
    traj = data["traj_id"].reshape(-1)
    first = torch.tensor([int((traj == t).nonzero()[0]) for t in traj.unique()])
    return data["state", "position"][first, 0]


def test_collection_kwargs_shape_the_data_but_not_the_task(tmp_path):
    folder = tmp_path / "wide"
    wide = {"initial_x_range": [0.1, 1.9]}
    summary = collect_transitions("floor_positioning", 256, folder, collection_kwargs=wide, **SMALL)
    assert summary["problem_kwargs"] == {} and summary["collection_kwargs"] == wide
    manifest = read_manifest(folder)
    assert manifest["problem_kwargs"] == {} and manifest["collection_kwargs"] == wide
    start_x = _start_x(folder)
    # the task's own start region is x in [0.8, 1.2]; the collection's reaches far beyond it
    assert ((start_x < 0.8) | (start_x > 1.2)).any() and ((start_x >= 0.1) & (start_x <= 1.9)).all()
    with pytest.raises(TransitionDataError, match="collection_kwargs"):
        collect_transitions("floor_positioning", 512, folder, collection_kwargs={}, **SMALL)
    # by default a resumed data set keeps its own, and a new one takes the problem's exploration start
    assert collect_transitions("floor_positioning", 384, folder, **SMALL)["collection_kwargs"] == wide
    fresh = collect_transitions("floor_positioning", 128, tmp_path / "default", **SMALL)
    assert fresh["collection_kwargs"] == {"initial_x_range": [0.1, 1.9], "initial_y_range": [0.02, 0.48]}
    assert fresh["problem_kwargs"] == {}
    task_start = collect_transitions("floor_positioning", 128, tmp_path / "task", collection_kwargs={}, **SMALL)
    assert task_start["collection_kwargs"] == {}
    start_x = _start_x(tmp_path / "task")
    assert ((start_x >= 0.8) & (start_x <= 1.2)).all()
    # data sets written before the option count as collected with none
    plain = tmp_path / "plain"
    collect_transitions("floor_positioning", 128, plain, **SMALL)
    record = json.loads((plain / "manifest.json").read_text())
    del record["collection_kwargs"]
    (plain / "manifest.json").write_text(json.dumps(record))
    assert collect_transitions("floor_positioning", 256, plain, **SMALL)["num_transitions"] == 256
