"""Train VOiLA's networks in your own loop: offline data in a replay buffer, TorchRL LossModules.

``voila train`` does this with checkpoints, provenance and three stages; this script is the
bare loop to copy and edit: collect random-policy transitions, flatten them into learning
tuples ``(s, a, s', o)``, put them in a ``TensorDictReplayBuffer``, and step an optimizer on
the diffusion (transition model) and contrastive (likelihood) losses.

    python examples/train_own_loop.py --transitions 4000 --steps 500
"""
from __future__ import annotations

import argparse
import tempfile

import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_voila.data import SpecCodec, collect_transitions, flatten_transitions, load_transitions
from torchrl_voila.envs import make_model
from torchrl_voila.modules import Denoiser, LikelihoodModel
from torchrl_voila.objectives import ContrastiveLikelihoodLoss, DiffusionLoss


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problem", default="floor_positioning")
    parser.add_argument("--data", default=None, help="a data set folder (default: collect one into a temp folder)")
    parser.add_argument("--transitions", type=int, default=4000)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--hidden-dim", type=int, default=64)
    args = parser.parse_args(argv)
    torch.manual_seed(0)

    data_dir = args.data or tempfile.mkdtemp(prefix="voila-data-")
    collect_transitions(args.problem, args.transitions, data_dir, envs_per_worker=16, progress=False, verbose=False)
    raw = load_transitions(data_dir)  # a TensorDictReplayBuffer over the memory-mapped data set

    # Learning tuples as flat float vectors: the networks see states and observations as vectors.
    model = make_model(args.problem)
    state_codec, obs_codec = SpecCodec(model.state_spec), SpecCodec(model.observation_spec)
    tuples = flatten_transitions(raw.storage[:], state_codec, obs_codec)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(len(tuples)), batch_size=args.batch_size)
    buffer.extend(tuples)

    width = dict(hidden_dim=args.hidden_dim, num_layers=2, num_actions=model.num_actions)
    transition = Denoiser(sample_dim=state_codec.dim, cond_dim=state_codec.dim, **width)
    likelihood = LikelihoodModel(state_dim=state_codec.dim, obs_dim=obs_codec.dim, **width)
    losses = [DiffusionLoss(transition), ContrastiveLikelihoodLoss(likelihood)]
    losses[0].set_keys(sample="next_state", cond="state", action="action")  # learn p(s' | s, a)
    losses[1].set_keys(next_state="next_state", action="action", observation="observation")
    optimizer = torch.optim.Adam([p for loss in losses for p in loss.parameters()], lr=1e-3)

    history = []
    for step in range(args.steps):
        batch = buffer.sample()
        outputs = [loss(batch) for loss in losses]
        total = sum(out[loss.loss_key] for out, loss in zip(outputs, losses))
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        history.append({loss.loss_key: float(out[loss.loss_key]) for out, loss in zip(outputs, losses)})
        if (step + 1) % max(1, args.steps // 5) == 0:
            print(f"step {step + 1}: " + ", ".join(f"{k} {v:.4f}" for k, v in history[-1].items()))
    return {"history": history, "networks": {"transition": transition, "likelihood": likelihood}}


if __name__ == "__main__":
    main()
