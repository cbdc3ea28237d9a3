"""The batched, stateless generative POMDP model contract.

Every planner, the particle filter, :class:`~torchrl_voila.envs.POMDPEnv` and the
benchmarks talk to a problem only through :class:`POMDPModel`. Hand-crafted problems
(:mod:`torchrl_voila.envs.problems`) and learned models
(:class:`~torchrl_voila.envs.learned.LearnedPOMDPModel`) both implement it, so none of
those consumers knows which one it holds.

Conventions (one simulation = one row of the leading batch dimension ``N``):

* ``td["state"]``: a (possibly nested) TensorDict of per-simulation state tensors, described
  by :attr:`POMDPModel.state_spec` (no batch dims).
* ``td["action"]``: ``int64[N]``, in ``[0, num_actions)``.
* :meth:`POMDPModel.step` writes ``("next", "state")``, ``("next", "observation")``,
  ``("next", "reward")`` (``float32[N]``) and ``("next", "terminated")`` (``bool[N]``).
* Episode-level known facts (a known obstacle map, rock positions) are a *task*: a TensorDict
  drawn by :meth:`POMDPModel.sample_task` and copied into every particle by
  :meth:`POMDPModel.initial_belief`. Problems without one return an empty TensorDict.
* Randomness always comes from a ``torch.Generator``: the one passed in, or the model's own
  (:attr:`POMDPModel.generator`, reseeded with :meth:`POMDPModel.manual_seed`); never torch's
  global RNG. Generators pickle as their state bytes (:mod:`~torchrl_voila.envs.picklable`),
  so a model crosses process boundaries (spawned collector workers) with its stream intact.

Batch shapes: the public methods accept any batch shape and flatten it for the subclass hooks
(``_step``, ``_observation_log_prob``, ...) which only ever see a flat ``[N]`` batch.
"""
from __future__ import annotations

import abc
import math
from typing import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, TensorSpec

from torchrl_voila.envs.picklable import PicklableGenerators
from torchrl_voila.envs.validation import (
    check_action,
    check_observation,
    check_state,
)

__all__ = ["POMDPModel"]


class POMDPModel(PicklableGenerators, abc.ABC):
    """Base class of batched generative POMDP models.

    Subclasses set, in ``__init__``: :attr:`state_spec` (a :class:`~torchrl.data.Composite`),
    :attr:`action_spec` (:class:`~torchrl.data.Categorical`), :attr:`observation_spec`,
    :attr:`discount`, :attr:`max_episode_steps`, and implement :meth:`_initial_belief` and
    :meth:`_step`; :meth:`_observation_log_prob` where the filter needs it (every problem
    here has one). Optional hooks: :meth:`_observation_key` (discrete observations),
    :meth:`_leaf_value`, :meth:`_leaf_option_values` with :attr:`num_leaf_options`,
    :meth:`_rejuvenate`, :meth:`_sample_task` with :attr:`task_spec`.

    Examples:
        >>> from torchrl_voila.envs.problems import Tiger
        >>> model = Tiger(seed=0)
        >>> belief = model.initial_belief(4)
        >>> belief["state"].shape
        torch.Size([4])
        >>> td = belief.clone().set("action", torch.zeros(4, dtype=torch.long))
        >>> out = model.step(td)
        >>> out["next", "reward"]
        tensor([-1., -1., -1., -1.])
    """

    #: Per-simulation state spec (no batch dims); ``td["state"]`` follows it.
    state_spec: Composite
    #: Discrete action spec (no batch dims).
    action_spec: Categorical
    #: Observation spec (no batch dims).
    observation_spec: TensorSpec
    #: Episode-level known facts; empty for problems without any.
    task_spec: Composite
    #: Discount factor ``gamma``.
    discount: float
    #: Truncation length of an episode (benchmarks.md section 4c).
    max_episode_steps: int
    #: Depth of the default random-rollout leaf value.
    rollout_depth: int = 10
    #: Whether :meth:`step` checks values (action range, NaN) as well as shapes.
    validate_inputs: bool = True
    #: Constructor arguments under which a random policy explores the whole world, for
    #: task-agnostic offline data (e.g. a start region wider than the task's initial belief).
    #: ``voila collect`` / ``collect_transitions`` use them for collection only, unless told
    #: otherwise; empty when the task's own start already does.
    exploration_kwargs: dict = {}
    #: How each state leaf behaves under a step, for learned models (key -> role). Leaves not
    #: named are *dynamic*: a learned transition predicts them. ``"static"``: a step never
    #: changes the leaf (task data, maps, rock positions), so a learned transition copies it;
    #: ``"derived"``: a function of the other leaves (a distance field), recomputed by
    #: :meth:`derive_state` and never learned. Read by :func:`~torchrl_voila.data.state_codecs`.
    state_leaf_roles: dict = {}
    #: The state leaves the observation depends on (a camera sees a robot's pose and the walls,
    #: not its velocities): a learned likelihood reads only these (``TrainingConfig.likelihood_state_keys``).
    #: Empty: every leaf.
    likelihood_state_keys: tuple = ()
    #: Width of :meth:`likelihood_features`: features of a state that the problem computes from it
    #: (a camera's view of the scene's geometry) and that a learned likelihood may read beside the
    #: leaves (``TrainingConfig.likelihood_features``); never learned. 0: none declared.
    likelihood_feature_dim: int = 0
    #: Leaves of :attr:`likelihood_state_keys` that :meth:`likelihood_features` describe in the
    #: sensor's own terms (a layout's id, whose walls the view profile shows): a likelihood that
    #: reads the features and the declared keys leaves them out.
    likelihood_features_replace: tuple = ()
    #: ``TrainingConfig`` values this problem's learned model trains with where the caller leaves
    #: a field at its default (``trainers.config.with_problem_defaults``; ``voila train
    #: --no-problem-defaults``: the package's defaults). Empty: the package's defaults.
    training_defaults: dict = {}
    #: Integer state leaves that are bit masks (key -> bits per word): learned models see bits.
    state_bitmasks: dict = {}
    #: The next state is a function of ``(state, action)`` (noise only in observations, if
    #: anywhere). Training records it: a learned model of such a problem draws its transition
    #: at temperature 0 (``LearnedPOMDPModel.transition_temperature``).
    deterministic_dynamics: bool = False
    #: What :meth:`leaf_value` is known to be, for a planner's backup (VOPP's
    #: ``leaf_bound="model"``): ``"upper"``, never below the value of the state's belief under
    #: an optimal policy (a full-information value); ``"lower"``, the value of a policy that can
    #: always be followed (so the belief's value is at least its mean); ``"none"``: neither.
    leaf_value_bound: str = "none"
    #: How many commitment options :meth:`leaf_option_values` values (0: none declared). An
    #: option is a policy the agent can follow without further information (FloorPositioning:
    #: walk to the east end of the floor, or to the west end); VOPP's ``belief_leaf`` values a
    #: node by the best option's mean over the node's belief, ``max_k mean_s V_k(s)``.
    num_leaf_options: int = 0

    def __init__(self, *, device: torch.device | str = "cpu", seed: int | None = 0) -> None:
        self.device = torch.device(device)
        self.generator = torch.Generator(device=self.device)
        if seed is not None:
            self.generator.manual_seed(seed)
        self.task_spec = Composite(device=self.device)

    # ------------------------------------------------------------------ basic facts
    @property
    def num_actions(self) -> int:
        """Number of discrete actions ``|A|``."""
        return int(self.action_spec.space.n)

    @property
    def has_discrete_observations(self) -> bool:
        """True when the model maps observations to discrete ids (:meth:`observation_key`)."""
        return type(self)._observation_key is not POMDPModel._observation_key

    @property
    def name(self) -> str:
        return type(self).__name__

    def manual_seed(self, seed: int) -> "POMDPModel":
        """Reseed the model's own generator."""
        self.generator.manual_seed(int(seed))
        return self

    def _gen(self, generator: torch.Generator | None) -> torch.Generator:
        return self.generator if generator is None else generator

    # ------------------------------------------------------------------ device
    def to(self, device: torch.device | str) -> "POMDPModel":
        """Move every tensor attribute, spec, module and the generator to ``device``."""
        device = torch.device(device)
        if device == self.device:
            return self
        state = self.generator.get_state() if self.device.type == device.type else None
        for key, value in list(vars(self).items()):
            if isinstance(value, (torch.Tensor, TensorDictBase, TensorSpec, torch.nn.Module)):
                setattr(self, key, value.to(device))
        self.device = device
        seed = int(torch.randint(2**62, (), generator=self.generator).item()) if state is None else None
        self.generator = torch.Generator(device=device)
        if state is not None:
            self.generator.set_state(state)
        else:
            self.generator.manual_seed(seed)
        return self

    # ------------------------------------------------------------------ tasks
    def sample_task(self, batch_size: int | Sequence[int] = (), generator=None) -> TensorDict:
        """Draw the episode-level known facts (empty TensorDict if the problem has none)."""
        batch_size = torch.Size([batch_size] if isinstance(batch_size, int) else batch_size)
        n = math.prod(batch_size)
        task = self._sample_task(n, self._gen(generator))
        return task.reshape(batch_size)

    def _sample_task(self, n: int, generator: torch.Generator) -> TensorDict:
        return TensorDict({}, batch_size=[n], device=self.device)

    # ------------------------------------------------------------------ belief
    def initial_belief(
        self,
        num_particles: int,
        *,
        task: TensorDictBase | None = None,
        generator: torch.Generator | None = None,
    ) -> TensorDict:
        """Sample ``num_particles`` states from the initial belief.

        Returns a TensorDict of batch ``[*task.batch_size, num_particles]`` with key
        ``"state"``. With ``task=None`` a single task is drawn and shared by all particles.
        """
        if not isinstance(num_particles, int) or num_particles < 1:
            raise ValueError(f"num_particles must be a positive int, got {num_particles!r}")
        gen = self._gen(generator)
        if task is None:
            task = self._sample_task(1, gen)[0]
        task = task.to(self.device)
        batch = task.batch_size
        n_tasks = math.prod(batch)
        flat_task = task.reshape(n_tasks)
        # Repeat the task once per particle: one flat call keeps subclasses loop-free.
        per_particle = flat_task.unsqueeze(1).expand(n_tasks, num_particles).reshape(-1)
        state = self._initial_belief(n_tasks * num_particles, per_particle, gen)
        if not isinstance(state, TensorDictBase):
            raise TypeError(f"{self.name}._initial_belief must return a TensorDict, got {type(state)}")
        memory = self._initial_filter_memory(state)
        return TensorDict(
            {"state": state, **memory}, batch_size=[n_tasks * num_particles], device=self.device
        ).reshape(*batch, num_particles)

    def _initial_filter_memory(self, state: TensorDict) -> dict:
        """Per-particle leaves a problem's :meth:`propose` keeps beside ``"state"`` (default none).

        They are part of the belief, not of the state: the filter resamples them with their
        particles, and planners never see them.
        """
        return {}

    @abc.abstractmethod
    def _initial_belief(self, n: int, task: TensorDict, generator: torch.Generator) -> TensorDict:
        """Return ``n`` sampled states (a TensorDict of batch ``[n]``); ``task`` has batch ``[n]``."""

    # ------------------------------------------------------------------ dynamics
    def step(
        self,
        td: TensorDictBase,
        *,
        generator: torch.Generator | None = None,
        validate: bool | None = None,
    ) -> TensorDictBase:
        """Simulate one step for every row of ``td`` (reads ``"state"``, ``"action"``).

        Writes ``("next", "state")``, ``("next", "observation")``, ``("next", "reward")``
        and ``("next", "terminated")`` into ``td`` and returns it.
        """
        validate = self.validate_inputs if validate is None else validate
        batch = td.batch_size
        state = td.get("state", None)
        action = td.get("action", None)
        if state is None or action is None:
            raise KeyError(f"{self.name}.step needs keys 'state' and 'action'; got {list(td.keys())}")
        check_action(self, action, batch, values=validate)
        check_state(self, state, batch)
        n = math.prod(batch)
        nxt = self._step(state.reshape(n), action.reshape(n), self._gen(generator))
        td.set("next", nxt.reshape(batch))
        return td

    @abc.abstractmethod
    def _step(self, state: TensorDict, action: torch.Tensor, generator: torch.Generator) -> TensorDict:
        """Return a TensorDict ``[N]`` with ``state``, ``observation``, ``reward``, ``terminated``."""

    def observation_log_prob(
        self,
        next_state: TensorDictBase,
        action: torch.Tensor,
        observation: torch.Tensor,
        *,
        validate: bool | None = None,
    ) -> torch.Tensor:
        """``log p(observation | next_state, action)`` for every row (exact or learned)."""
        validate = self.validate_inputs if validate is None else validate
        batch = next_state.batch_size
        check_action(self, action, batch, values=validate)
        check_observation(self, observation, batch, values=validate)
        n = math.prod(batch)
        obs_shape = observation.shape[len(batch):]
        out = self._observation_log_prob(
            next_state.reshape(n), action.reshape(n), observation.reshape(n, *obs_shape)
        )
        return out.reshape(batch)

    def _observation_log_prob(self, next_state, action, observation) -> torch.Tensor:
        raise NotImplementedError(f"{self.name} does not provide observation_log_prob")

    def encode_observation(self, observation: torch.Tensor) -> torch.Tensor:
        """An observation of the real environment in this model's own form (any batch shape).

        The identity here; a learned model of image observations returns its latent
        (:meth:`LearnedPOMDPModel.encode_observation <torchrl_voila.envs.learned.LearnedPOMDPModel.encode_observation>`).
        The particle filter and the planner's tree reuse call it on every observation they receive.
        """
        return observation

    def observation_key(self, observation: torch.Tensor) -> torch.Tensor:
        """Discrete id (``int64``) of each observation; only for discrete-observation models."""
        if not self.has_discrete_observations:
            raise NotImplementedError(
                f"{self.name} has continuous observations: no observation_key (the planner "
                "uses progressive widening instead)"
            )
        event_ndim = len(self.observation_spec.shape)
        batch = observation.shape[: observation.ndim - event_ndim]
        n = math.prod(batch)
        return self._observation_key(observation.reshape(n, *self.observation_spec.shape)).reshape(batch)

    def _observation_key(self, observation: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    @property
    def num_observation_keys(self) -> int | None:
        """Number of distinct observation ids, when finite and known (else None)."""
        return None

    def reward_and_termination(
        self, state: TensorDictBase, action: torch.Tensor, next_state: TensorDictBase
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The task's reward ``float32[N]`` and termination ``bool[N]`` as known functions of
        ``(state, action, next_state)`` (flat batch ``[N]``).

        Where the reward is random given ``(state, action, next_state)`` (Navigation's blocked
        move, which looks like a slip to STAY), a problem returns its conditional mean: every
        expected return is unchanged. Optional: problems that provide it can be learned by
        :class:`~torchrl_voila.envs.learned.LearnedPOMDPModel`, which learns dynamics and
        observations but takes rewards and terminals from the task.
        """
        raise NotImplementedError(f"{self.name} does not expose reward_and_termination")

    def derive_state(self, state: TensorDictBase, previous: TensorDictBase | None = None) -> TensorDictBase:
        """Recompute the ``"derived"`` leaves of :attr:`state_leaf_roles` from the others.

        ``state`` holds every other leaf; the derived ones are set on it (any batch shape) and
        it is returned. ``previous`` (same batch, complete) is the state ``state`` was made
        from: a problem may keep its derived leaves where their inputs are unchanged (a
        distance field of a map a step did not touch). A learned model calls it after each
        learned step.
        """
        if "derived" not in self.state_leaf_roles.values():
            return state
        batch = state.batch_size
        n = math.prod(batch)
        out = self._derive_state(state.reshape(n), None if previous is None else previous.reshape(n))
        return out.reshape(batch)

    def _derive_state(self, state: TensorDict, previous: TensorDict | None) -> TensorDict:
        derived = [key for key, role in self.state_leaf_roles.items() if role == "derived"]
        raise NotImplementedError(f"{self.name} declares derived state leaves {derived} but no _derive_state")

    def likelihood_features(self, state: TensorDictBase) -> torch.Tensor:
        """``float32[*B, likelihood_feature_dim]``: the problem's derived features of ``state`` (any
        batch shape) that a learned likelihood reads beside the state's leaves.

        A function of the state alone, computed the same way for the training data and for every
        particle, so that what the network learns is a function of what the sensor can see (the
        geometry in view) rather than of a layout's id, which cannot carry over to a layout the
        data never held."""
        if not self.likelihood_feature_dim:
            raise NotImplementedError(f"{self.name} declares no likelihood features (likelihood_feature_dim = 0)")
        batch = state.batch_size
        out = self._likelihood_features(state.reshape(math.prod(batch)))
        return out.reshape(*batch, self.likelihood_feature_dim)

    def _likelihood_features(self, state: TensorDict) -> torch.Tensor:
        raise NotImplementedError(f"{self.name} declares likelihood_feature_dim but no _likelihood_features")

    def is_success(self, state: TensorDictBase) -> torch.Tensor:
        """Whether reaching ``state`` as a terminal state counts as task success (``bool``).

        Default: every terminal state is a success (Navigation's goal, MARS's exit); problems
        with failing terminals (FloorPositioning's wrong goal) override :meth:`_is_success`.
        """
        batch = state.batch_size
        return self._is_success(state.reshape(math.prod(batch))).reshape(batch)

    def _is_success(self, state: TensorDict) -> torch.Tensor:
        return torch.ones(state.batch_size[0], dtype=torch.bool, device=self.device)

    # ------------------------------------------------------------------ heuristics
    def leaf_value(
        self,
        state: TensorDictBase,
        depth: int | torch.Tensor = 0,
        *,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Heuristic value of ``state`` at a search frontier (``float32``, state's batch shape).

        Default: a vectorized uniform-random rollout of :attr:`rollout_depth` steps.
        """
        batch = state.batch_size
        n = math.prod(batch)
        return self._leaf_value(state.reshape(n), depth, self._gen(generator)).reshape(batch)

    def _leaf_value(self, state: TensorDict, depth, generator: torch.Generator) -> torch.Tensor:
        return self.random_rollout_value(state, self.rollout_depth, generator)

    def leaf_option_values(self, state: TensorDictBase) -> torch.Tensor:
        """Per-state values of the :attr:`num_leaf_options` commitment options, ``float32[..., K]``.

        ``V_k(s)`` is the return from ``s`` of following option ``k``; a belief that must commit
        now is worth ``max_k E_b[V_k(s)]``, a followable policy's value, where the full-information
        :meth:`leaf_value` is ``E_b[max_k V_k(s)]``-like: high on a belief that does not yet know
        which option is right.

        Examples:
            >>> from torchrl_voila.envs.problems import FloorPositioning
            >>> model = FloorPositioning(seed=0)
            >>> state = TensorDict({"position": torch.tensor([[1.0, 0.25], [1.0, 0.75]])}, batch_size=[2])
            >>> model.leaf_option_values(state)     # east end: the bottom's goal, the top's wrong goal
            tensor([[  68.5887, -100.0000],
                    [-100.0000,   68.5887]])
        """
        if self.num_leaf_options < 1:
            raise NotImplementedError(f"{self.name} declares no leaf options (num_leaf_options = 0)")
        batch = state.batch_size
        n = math.prod(batch)
        return self._leaf_option_values(state.reshape(n)).reshape(*batch, self.num_leaf_options)

    def _leaf_option_values(self, state: TensorDict) -> torch.Tensor:
        """Flat hook of :meth:`leaf_option_values`: ``[N]`` states to ``[N, num_leaf_options]``."""
        raise NotImplementedError(f"{self.name} declares no leaf options (num_leaf_options = 0)")

    def random_rollout_value(self, state: TensorDict, horizon: int, generator: torch.Generator) -> torch.Tensor:
        """Discounted return of a uniform-random policy for ``horizon`` steps (flat batch)."""
        n = state.batch_size[0]
        value = torch.zeros(n, device=self.device)
        alive = torch.ones(n, dtype=torch.bool, device=self.device)
        scale = 1.0
        for _ in range(horizon):  # loop over depth only; every step is batched over N
            action = torch.randint(self.num_actions, (n,), generator=generator, device=self.device)
            nxt = self._step(state, action, generator)
            value = value + scale * nxt["reward"] * alive
            alive = alive & ~nxt["terminated"]
            state = nxt["state"]
            scale *= self.discount
        return value

    def rejuvenate(
        self,
        belief: TensorDictBase,
        action: torch.Tensor,
        observation: torch.Tensor,
        *,
        prior: TensorDictBase | None = None,
        generator: torch.Generator | None = None,
        log_likelihood: torch.Tensor | None = None,
    ) -> TensorDictBase:
        """The problem's particle rejuvenation after a filter update (default: none).

        ``belief`` has batch ``[B, P]``, ``action`` ``[B]``, ``observation`` ``[B, *obs]``;
        ``prior`` is the belief before the update (same batch), for problems that redraw
        from pre-update marginals. ``log_likelihood`` ``[B, P]``, when the caller has it, is
        what :meth:`propose` returned as ``"log_likelihood"`` for these (resampled) particles,
        so that a rejuvenation that weighs them need not compute it again (ignored here).
        """
        return self._rejuvenate(belief, action, observation, prior, self._gen(generator))

    def _rejuvenate(self, belief, action, observation, prior, generator):
        return belief

    def propose(
        self,
        belief: TensorDictBase,
        action: torch.Tensor,
        observation: torch.Tensor,
        *,
        generator: torch.Generator | None = None,
    ) -> TensorDictBase:
        """The particle filter's proposal: move every particle and weigh it by ``observation``.

        ``belief`` has batch ``[B, P]`` (``"state"`` and any filter memory of
        :meth:`_initial_filter_memory`), ``action`` ``[B]``, ``observation`` ``[B, *obs]``;
        inputs are trusted (the filter has checked them). Returns the proposed, not yet
        resampled belief ``[B, P]`` with two more keys: ``"terminated"`` and ``"log_weight"``
        (``float32``, the log importance weight; ``-inf`` = impossible), and optionally a
        third, ``"log_likelihood"``: the particles' observation log-likelihood as the
        model's :meth:`rejuvenate` uses it, which the filter passes back to it at the
        resampled particles (:class:`~torchrl_voila.envs.LearnedPOMDPModel` does this).

        The default is the bootstrap proposal: sample ``s' ~ T(s, a)`` and weigh by
        ``log p(o | s', a)``. A problem that can draw part of ``s'`` from its posterior
        given ``o`` overrides :meth:`_propose` (see
        :class:`~torchrl_voila.envs.problems.Navigation`).
        """
        return self._propose(belief, action, observation, self._gen(generator))

    def _propose(self, belief, action, observation, generator):
        b, p = belief.batch_size
        actions = action.unsqueeze(1).expand(b, p)
        td = TensorDict({"state": belief["state"], "action": actions}, batch_size=[b, p], device=belief.device)
        nxt = self.step(td, generator=generator, validate=False)["next"]
        obs = observation.unsqueeze(1).expand(b, p, *observation.shape[1:])
        log_w = self.observation_log_prob(nxt["state"], actions, obs, validate=False).float()
        out = belief.copy()  # filter memory, if any, carried unchanged
        out.set("state", nxt["state"])
        out.set("terminated", nxt["terminated"])
        out.set("log_weight", log_w)
        return out

    # ------------------------------------------------------------------ misc
    def __repr__(self) -> str:
        return (
            f"{self.name}(num_actions={self.num_actions}, discount={self.discount}, "
            f"max_episode_steps={self.max_episode_steps}, device={self.device})"
        )
