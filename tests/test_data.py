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
    original = collection.disk.write_rows

    def spy(out_dir, layout, start, data):
        chunks.append(data.clone())
        return original(out_dir, layout, start, data)

    monkeypatch.setattr(collection.disk, "write_rows", spy)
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
    # the storage grew in place to the larger target, still in TorchRL's layout
    from torchrl.data import LazyMemmapStorage

    storage = LazyMemmapStorage(read_manifest(folder)["capacity"])
    storage.loads(folder / "storage")
    assert len(storage) == 500 and torch.equal(storage[:]["action"], data["action"])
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
    original = collection.disk.write_rows
    calls = []

    def crashing(out_dir, layout, start, data):
        calls.append(start)
        if len(calls) == 3:  # die half-way through writing the third chunk
            original(out_dir, layout, start, data[:10])
            raise KeyboardInterrupt("simulated crash")
        return original(out_dir, layout, start, data)

    monkeypatch.setattr(collection.disk, "write_rows", crashing)
    with pytest.raises(KeyboardInterrupt):
        collect_transitions("floor_positioning", 500, folder, **SMALL)
    assert read_manifest(folder)["num_transitions"] == 256
    assert len(load_transitions(folder)) == 256  # the half-written rows are not counted (nor checksummed)
    monkeypatch.setattr(collection.disk, "write_rows", original)
    collect_transitions("floor_positioning", 500, folder, **SMALL)
    assert len(load_transitions(folder)) == 500
    assert sorted(p.name for p in folder.iterdir()) == [
        ".lock", "buffer_metadata.json", "manifest.json", "storage", "summary.json", "writer"]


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
    (broken / "storage" / "next" / "observation.memmap").unlink()
    with pytest.raises(TransitionDataError, match="leaf 'next/observation': .*observation.memmap does not exist"):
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
    assert codec.dim == 2 + 6 + 5  # the categorical cell is one-hot
    state = spec.rand((7,))
    back = codec.decode(codec.encode(state))
    for key in spec.keys(True, True):
        assert torch.equal(back[key], state[key]) and back[key].dtype == state[key].dtype
    # out-of-space vectors are projected into the spec; a categorical decodes by argmax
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


def test_collect_arg_sets_one_exploration_setting_and_keeps_the_others(tmp_path):
    """`voila collect --collect-arg K=V` goes on top of the problem's exploration_kwargs."""
    from torchrl_voila.cli.main import main

    out = tmp_path / "data"
    assert main(["collect", "--problem", "floor_positioning", "--transitions", "128", "--envs-per-worker", "8",
                 "--frames-per-batch", "128", "--no-progress", "--collect-arg", "initial_x_range=[0.2,1.8]",
                 "--out", str(out)]) == 0
    assert read_manifest(out)["collection_kwargs"] == {"initial_x_range": [0.2, 1.8],
                                                       "initial_y_range": [0.02, 0.48]}  # the exploration's own
    start_x = _start_x(out)
    assert ((start_x >= 0.2) & (start_x <= 1.8)).all() and ((start_x < 0.8) | (start_x > 1.2)).any()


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


# ---------------------------------------------------------------------------- integrity and safety
@pytest.fixture(scope="module")
def small_data_set(tmp_path_factory):
    folder = tmp_path_factory.mktemp("integrity") / "ds"
    collect_transitions("floor_positioning", 256, folder, **SMALL)
    return folder


def _copy(folder, tmp_path):
    target = tmp_path / "copy"
    shutil.copytree(folder, target)
    return target


def test_manifest_records_every_leaf_and_torchrl_reads_the_folder(small_data_set):
    from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

    manifest = read_manifest(small_data_set)
    record = manifest["leaves"]["next/state/position"]
    assert record["shape"] == [2] and record["dtype"] == "float32" and record["bytes"] == 256 * 2 * 4
    assert len(record["sha256"]) == 64 and record["file"] == "storage/next/state/position.memmap"
    assert manifest["checksum"] == collection.data_set_checksum(manifest) == load_transitions(small_data_set).checksum
    # TorchRL's own loaders read the same folder
    ours = _data(small_data_set)
    buffer = TensorDictReplayBuffer(storage=LazyMemmapStorage(manifest["capacity"]))
    buffer.loads(small_data_set)
    assert len(buffer) == 256
    _assert_same(buffer[:].exclude("index").to_tensordict(), ours)
    storage = LazyMemmapStorage(manifest["capacity"])
    storage.loads(small_data_set / "storage")
    assert len(storage) == 256


def test_a_truncated_leaf_is_an_error_and_the_file_is_not_grown(small_data_set, tmp_path):
    folder = _copy(small_data_set, tmp_path)
    leaf = folder / "storage" / "state" / "position.memmap"
    with open(leaf, "r+b") as file:
        file.truncate(100)
    with pytest.raises(TransitionDataError, match=r"leaf 'state/position': .*position.memmap is truncated \(100 bytes"):
        load_transitions(folder)
    assert leaf.stat().st_size == 100
    with pytest.raises(TransitionDataError, match="truncated"):  # resuming refuses to append to it as well
        collect_transitions("floor_positioning", 512, folder, **SMALL)
    assert leaf.stat().st_size == 100


def test_a_flipped_bit_or_an_edited_count_is_an_error(small_data_set, tmp_path):
    folder = _copy(small_data_set, tmp_path)
    leaf = folder / "storage" / "next" / "observation.memmap"
    blob = bytearray(leaf.read_bytes())
    blob[17] ^= 0x04
    leaf.write_bytes(bytes(blob))
    with pytest.raises(TransitionDataError, match="leaf 'next/observation'.*does not match its checksum"):
        load_transitions(folder)
    folder = tmp_path / "edited"
    shutil.copytree(small_data_set, folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["num_transitions"] = 250
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(TransitionDataError, match="inconsistent"):
        load_transitions(folder)
    manifest["chunks"][-1]["num_transitions"] -= 6  # a consistent-looking edit: the byte sizes give it away
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(TransitionDataError, match="the manifest is damaged or was edited"):
        load_transitions(folder)


class _Payload:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))


def test_a_crafted_data_set_runs_no_code_and_names_no_outside_file(small_data_set, tmp_path):
    import pickle

    folder = _copy(small_data_set, tmp_path)
    marker = tmp_path / "marker"
    # a pickled field next to the memmaps, even declared in tensordict's own metadata, is never read
    (folder / "storage" / "evil.pickle").write_bytes(pickle.dumps(_Payload(marker)))
    meta = json.loads((folder / "storage" / "meta.json").read_text())
    meta["evil"] = {"type": "pickle"}
    (folder / "storage" / "meta.json").write_text(json.dumps(meta))
    assert len(load_transitions(folder)) == 256
    manifest = json.loads((folder / "manifest.json").read_text())
    for name, record in (("evil", {"shape": [], "dtype": "object", "bytes": 0, "sha256": ""}),
                         ("../../outside", {"shape": [1], "dtype": "float32", "bytes": 1024, "sha256": ""})):
        crafted = dict(manifest, leaves={**manifest["leaves"], name: record})
        (folder / "manifest.json").write_text(json.dumps(crafted))
        with pytest.raises(TransitionDataError, match="dtype 'object'|not a plain key path"):
            load_transitions(folder)
    assert not marker.exists()


def test_a_second_writer_fails_at_once_with_a_clear_message(small_data_set, tmp_path):
    import fcntl
    import os
    import time

    folder = _copy(small_data_set, tmp_path)
    before = (folder / "manifest.json").read_text()
    fd = os.open(folder / ".lock", os.O_RDWR)  # another process's collect, as the kernel sees it
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        start = time.perf_counter()
        with pytest.raises(TransitionDataError, match="another process is writing the data set at .*wait for it"):
            collect_transitions("floor_positioning", 512, folder, **SMALL)
        assert time.perf_counter() - start < 5
        with pytest.raises(TransitionDataError, match="another process is writing"):
            load_transitions(folder)  # and nobody reads half-committed rows meanwhile
    finally:
        os.close(fd)
    assert (folder / "manifest.json").read_text() == before
    assert len(load_transitions(folder)) == 256


def test_foreign_folders_are_refused_and_unknown_files_never_deleted(small_data_set, tmp_path):
    foreign = tmp_path / "photos"
    foreign.mkdir()
    (foreign / "holiday.jpg").write_bytes(b"jpeg")
    (foreign / "chunks").mkdir()
    (foreign / "chunks" / "notes.txt").write_text("mine")
    with pytest.raises(TransitionDataError, match="is not empty and holds no data set .*found chunks, holiday.jpg"):
        collect_transitions("floor_positioning", 128, foreign, **SMALL)
    assert sorted(p.name for p in foreign.iterdir()) == ["chunks", "holiday.jpg"]
    assert (foreign / "chunks" / "notes.txt").read_text() == "mine"
    folder = _copy(small_data_set, tmp_path)
    (folder / "README.txt").write_text("keep me")
    (folder / "storage" / "extra.bin").write_bytes(b"x")
    collect_transitions("floor_positioning", 384, folder, **SMALL)
    assert (folder / "README.txt").read_text() == "keep me" and (folder / "storage" / "extra.bin").exists()
    assert len(load_transitions(folder)) == 384


def test_loaded_buffers_are_read_only_views_of_the_files(small_data_set, tmp_path):
    folder = _copy(small_data_set, tmp_path)
    before = collection.data_set_checksum(read_manifest(folder))
    buffer = load_transitions(folder)
    buffer[:]["action"]  # a sample is a copy; writing to the storage itself stays private too
    storage = buffer.storage._storage
    storage["action"][:] = 0
    assert load_transitions(folder).checksum == before
    assert torch.equal(_data(folder)["action"], _data(small_data_set)["action"])


def test_collect_takes_a_device_and_refuses_one_it_cannot_use(tmp_path):
    folder = tmp_path / "ds"
    summary = collect_transitions("tiger", 64, folder, device="cpu", **SMALL)
    assert summary["num_transitions"] == 64 and len(load_transitions(folder)) == 64
    with pytest.raises(ValueError, match="collect_transitions\\(device=...\\): 'gpu' is not a torch device"):
        collect_transitions("tiger", 64, tmp_path / "other", device="gpu", **SMALL)
    assert not (tmp_path / "other").exists()  # refused before the folder is touched
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="'cuda' is not available"):
            collect_transitions("tiger", 64, tmp_path / "other", device="cuda", **SMALL)
        assert not (tmp_path / "other").exists()
