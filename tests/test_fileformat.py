"""Untrusted files: crafted models and checkpoints run nothing; damage is caught by checksums."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from torchrl_voila.envs import LearnedPOMDPModel
from torchrl_voila.envs.problems.floor_positioning import FloorPositioning
from torchrl_voila.io import (
    CheckpointError,
    file_checksum,
    load_checkpoint,
    save_checkpoint,
    state_checksum,
)
from torchrl_voila.io.fileformat import FORMAT
from torchrl_voila.modules import Generator, LikelihoodModel

TINY = dict(hidden_dim=8, num_layers=1)
KWARGS = {
    "transition_generator": dict(sample_dim=2, cond_dim=2, num_actions=9, **TINY),
    "observation_generator": dict(sample_dim=4, cond_dim=2, num_actions=9, **TINY),
    "likelihood": dict(state_dim=2, num_actions=9, obs_dim=4, **TINY),
}


def _model() -> LearnedPOMDPModel:
    torch.manual_seed(0)
    return LearnedPOMDPModel(
        FloorPositioning(seed=0), Generator(**KWARGS["transition_generator"]),
        Generator(**KWARGS["observation_generator"]), LikelihoodModel(**KWARGS["likelihood"]),
        network_kwargs=KWARGS, problem={"name": "floor_positioning", "kwargs": {}},
    )


def _forge(path, state, kind="learned_model", checksum="valid") -> None:
    """Write a file as an attacker would: any content, with a checksum that matches it."""
    payload = {"format": FORMAT, "kind": kind, "state": state}
    if checksum == "valid":
        payload["checksum"] = state_checksum(state)
    elif checksum is not None:
        payload["checksum"] = checksum
    torch.save(payload, path)


@pytest.mark.parametrize("target", ["os:system", "builtins:exec", "subprocess:getoutput",
                                    "torchrl_voila.modules.networks:os.system", "torchrl_voila.modules:Generator.mro"])
def test_a_crafted_model_naming_any_other_callable_runs_nothing(tmp_path, target):
    path, marker = tmp_path / "learned_model.pt", tmp_path / "marker"
    state = _model().state_dict()
    state["networks"]["likelihood"]["class"] = target
    state["networks"]["likelihood"]["kwargs"] = {"command": f"touch {marker}"}
    _forge(path, state)
    with pytest.raises(CheckpointError, match="not one of the allowed network classes"):
        LearnedPOMDPModel.load(path)
    assert not marker.exists()


def test_a_crafted_model_cannot_pass_objects_or_bad_values(tmp_path):
    state = _model().state_dict()
    state["networks"]["likelihood"]["kwargs"] = {"hidden_dim": 8, "": 1}
    _forge(tmp_path / "a.pt", state)
    with pytest.raises(CheckpointError, match="not an identifier"):
        LearnedPOMDPModel.load(tmp_path / "a.pt")
    state = _model().state_dict()
    state["likelihood_exponent"] = "0.3; import os"
    _forge(tmp_path / "b.pt", state)
    with pytest.raises(CheckpointError, match="likelihood_exponent must be a number"):
        LearnedPOMDPModel.load(tmp_path / "b.pt")
    state = _model().state_dict()
    state["problem"] = {"name": "floor_positioning", "kwargs": {"seed": [torch.zeros(1)]}}
    _forge(tmp_path / "c.pt", state)
    with pytest.raises(CheckpointError, match="problem: constructor argument 'seed'"):
        LearnedPOMDPModel.load(tmp_path / "c.pt")


class _Payload:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_pickled_object_in_a_checkpoint_is_refused_never_run(tmp_path):
    marker = tmp_path / "marker"
    torch.save({"format": FORMAT, "kind": "learned_model", "state": {"x": _Payload(marker)}},
               tmp_path / "evil.pt")
    with pytest.raises(CheckpointError, match="holds more than plain data"):
        LearnedPOMDPModel.load(tmp_path / "evil.pt")
    with pytest.raises(CheckpointError, match="holds more than plain data"):
        load_checkpoint(tmp_path / "evil.pt", kind="stage")
    assert not marker.exists()


def test_the_allow_listed_classes_still_load_and_old_class_paths_too(tmp_path):
    model = _model()
    checksum = model.save(tmp_path / "m.pt")
    loaded = LearnedPOMDPModel.load(tmp_path / "m.pt")
    assert loaded.checksum == checksum == model.checksum
    for name in ("transition_generator", "observation_generator", "likelihood"):
        for key, value in getattr(model, name).state_dict().items():
            assert torch.equal(getattr(loaded, name).state_dict()[key], value), (name, key)
    state = model.state_dict()
    state["networks"]["likelihood"]["class"] = "torchrl_voila.modules.networks:LikelihoodModel"  # older files
    _forge(tmp_path / "old.pt", state)
    assert type(LearnedPOMDPModel.load(tmp_path / "old.pt").likelihood) is LikelihoodModel
    # a network the loader would refuse is refused when saving, not discovered at load time
    odd = LearnedPOMDPModel(FloorPositioning(), model.transition_generator, model.observation_generator,
                            _WrappedLikelihood(model.likelihood), network_kwargs=KWARGS)
    with pytest.raises(ValueError, match="can save only networks of torchrl_voila.modules"):
        odd.save(tmp_path / "odd.pt")
    assert not (tmp_path / "odd.pt").exists()


class _WrappedLikelihood(torch.nn.Module):
    def __init__(self, inner):
        super().__init__()
        self.inner = inner

    def forward(self, *args):
        return self.inner(*args)


def test_flipped_bits_and_edited_tensors_are_caught(tmp_path):
    path = tmp_path / "learned_model.pt"
    _model().save(path)
    # a tensor edited behind the checksum's back
    payload = torch.load(path, weights_only=True)
    weights = payload["state"]["networks"]["likelihood"]["state_dict"]
    key = next(k for k, v in weights.items() if v.is_floating_point() and v.numel() > 4)
    weights[key].view(-1)[3] += 1e-3
    torch.save(payload, tmp_path / "edited.pt")
    with pytest.raises(CheckpointError, match="is damaged: its content does not match the checksum"):
        LearnedPOMDPModel.load(tmp_path / "edited.pt")
    # a flipped bit inside a weight's bytes on disk
    blob = path.read_bytes()
    original = _model().likelihood.state_dict()[key]
    at = blob.find(original.numpy().tobytes())
    assert at > 0
    flipped = bytearray(blob)
    flipped[at + 5] ^= 0x01
    (tmp_path / "flipped.pt").write_bytes(bytes(flipped))
    with pytest.raises(CheckpointError, match="damaged|corrupt"):
        LearnedPOMDPModel.load(tmp_path / "flipped.pt")
    # a flip anywhere is an error, or lands in zip padding and leaves the content as it was
    reference = LearnedPOMDPModel.load(path).checksum
    for offset in range(0, len(blob), len(blob) // 23):
        flipped = bytearray(blob)
        flipped[offset] ^= 0x10
        (tmp_path / "flipped.pt").write_bytes(bytes(flipped))
        try:
            assert LearnedPOMDPModel.load(tmp_path / "flipped.pt").checksum == reference, offset
        except CheckpointError:
            pass


def test_unsealed_files_are_refused_unless_trusted_explicitly(tmp_path):
    torch.save({"format": FORMAT, "kind": "stage", "state": {"step": 1}}, tmp_path / "old.pt")
    with pytest.raises(CheckpointError, match="carries no checksum"):
        load_checkpoint(tmp_path / "old.pt", kind="stage")
    state = load_checkpoint(tmp_path / "old.pt", kind="stage", require_checksum=False)
    save_checkpoint(tmp_path / "old.pt", state, kind="stage")  # re-sealed
    assert load_checkpoint(tmp_path / "old.pt", kind="stage") == {"step": 1}
    with pytest.raises(TypeError, match="cannot checksum _Payload"):
        save_checkpoint(tmp_path / "x.pt", {"x": _Payload("m")}, kind="stage")
    assert not (tmp_path / "x.pt").exists()


def test_checksums_see_dtype_shape_and_every_bit():
    base = {"w": torch.zeros(2, 2), "n": [1, "a"]}
    assert state_checksum(base) == state_checksum({"n": [1, "a"], "w": torch.zeros(2, 2)})
    for other in ({"w": torch.zeros(4), "n": [1, "a"]}, {"w": torch.zeros(2, 2, dtype=torch.float64), "n": [1, "a"]},
                  {"w": torch.zeros(2, 2), "n": [1, "b"]}, {"w": torch.zeros(2, 2), "n": ["1", "a"]},
                  {"w": torch.zeros(2, 2), "n": (1, "a")}):
        assert state_checksum(other) != state_checksum(base)
    assert state_checksum({"w": torch.zeros(2, 2).t()}) == state_checksum({"w": torch.zeros(2, 2)})


def test_envs_import_nothing_above_them():
    """The file format lives below envs: importing envs.learned pulls in no trainer, cli or planner."""
    code = ("import sys, torchrl_voila.envs.learned; "
            "print(sorted(m for m in sys.modules if m.startswith(('torchrl_voila.trainers', 'torchrl_voila.cli', "
            "'torchrl_voila.planners', 'torchrl_voila.objectives'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
    assert file_checksum(__file__) == file_checksum(__file__, os.path.getsize(__file__))
