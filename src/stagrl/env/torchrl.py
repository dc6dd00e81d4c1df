"""A batched TorchRL ``EnvBase`` over :class:`SwarmEnv`: ``batch_size = [E]``, no per-env loop.

Like VMAS's TorchRL env, one :class:`SwarmEnv` of E episodes is stepped as one batch; the
env tensors are wrapped in a ``TensorDict``, never split per env. All shapes are fixed:
observed tasks are padded to K = ``max_obs_tasks`` per agent, global tasks to
A = ``max_global_tasks``, and what either cap drops is counted in ``info``.

Specs (E envs, N agents in the one group ``"agents"``, D = 6 + 12K, S = 6N + 7A;
defaults K = 32, A = 128)
=======================================================================

====================================  ================  =========================================
key                                   shape / dtype     meaning
====================================  ================  =========================================
``("agents", "observation")``         [E, N, D] f32     flat local star graph, the layout of
                                                        :mod:`stagrl.env.flat` (PettingZoo's too)
``("agents", "action_mask")``         [E, N, K+1] bool  0 always; slot k+1 if observed and free
``("agents", "action")``              [E, N] long       ``Categorical(K + 1)``, eq. 3; masked
``("agents", "reward")``              [E, N, 1] f32     eq. 7 per agent
``("agents", "info", "free")``        [E, N] bool       agent has no committed task
``("agents", "info", "in_service")``  [E, N] bool       agent is serving its target
``"state"``                           [E, S] f32        global state for centralised critics
``("info", "dropped_obs_tasks")``     [E] f32           observed tasks cut by the K cap this
                                                        step, summed over agents
``("info", "dropped_global_tasks")``  [E] f32           open tasks cut by the A cap this step
``("info", "episode_<metric>")``      [E] f32           the episode so far, every metric of
                                                        :meth:`SwarmEnv.episode_metrics`; -1
                                                        (:data:`stagrl.env.metrics.UNDEFINED`)
                                                        where undefined, never NaN
``"done"``, ``"truncated"``           [E, 1] bool       the horizon is reached (all envs at once)
``"terminated"``                      [E, 1] bool       always False (no termination)
====================================  ================  =========================================

The action spec's mask is updated at every step, so ``env.rand_step()`` and
``check_env_specs`` draw only allowed actions. An action the mask forbids (a committed
agent's choice, or a slot with no task) is the no-op 0, as :class:`SwarmEnv` ignores a
committed agent's action: collectors and policies that do not read the mask (TorchRL's
random ``SyncDataCollector(env, policy=None)``, a policy that reads a stale spec) run as
they come. ``strict=True`` makes it a ``ValueError`` instead; an action outside
``[0, K]`` always is.

Episodes and seeds: all E envs share the horizon, so they are done, and reset, together;
a partial ``"_reset"`` (some envs only) is a ``ValueError``. ``set_seed(s)`` (or
``seed=s`` at construction) makes the next reset start episode seeds ``s, s+1, ...,
s+E-1``, each reset after moves on to the next E seeds, and episode ``e`` of seed ``s + e``
is the one ``SwarmEnv`` plays for that seed, whatever E and whatever slot.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from stagrl.config import ScenarioConfig
from stagrl.env import flat
from stagrl.env.metrics import METRICS, UNDEFINED
from stagrl.env.swarm_env import SwarmEnv
from stagrl.utils import is_int

GROUP = "agents"
# every metric of SwarmEnv.episode_metrics, in order (METRICS plus the drop count)
EPISODE_KEYS = tuple(f"episode_{m}" for m in (*METRICS, "dropped_obs"))


class SwarmTorchRLEnv(EnvBase):
    """The swarm as a batched TorchRL env (specs in the module docstring).

    Args:
        config: the scenario (default :class:`ScenarioConfig`); its ``max_obs_tasks`` is
            replaced by ``max_obs_tasks``.
        num_envs: E, the batch size.
        max_obs_tasks: K, observed-task slots per agent.
        max_global_tasks: A, global task slots in ``"state"``.
        seed: the first reset's episode seed (env e plays ``seed + e``).
        device: only ``"cpu"`` (the simulator runs on the CPU).
        strict: a masked-out action is a ``ValueError`` (for debugging a policy) instead
            of the no-op 0.
    """

    batch_locked = True

    def __init__(
        self,
        config: ScenarioConfig | None = None,
        num_envs: int = 1,
        max_obs_tasks: int = 32,
        max_global_tasks: int = 128,
        seed: int = 0,
        device: str | torch.device = "cpu",
        strict: bool = False,
    ) -> None:
        for name, value in (
            ("num_envs", num_envs),
            ("max_obs_tasks", max_obs_tasks),
            ("max_global_tasks", max_global_tasks),
        ):
            if not is_int(value) or value <= 0:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if not is_int(seed):
            raise ValueError(f"seed must be an integer, got {seed!r}")
        if torch.device(device).type != "cpu":
            raise ValueError(f"device must be 'cpu' (the simulator runs on the CPU), got {device}")
        base = config if config is not None else ScenarioConfig()
        if not isinstance(base, ScenarioConfig):
            raise ValueError(f"config must be a ScenarioConfig, got {type(base).__name__}")
        super().__init__(device="cpu", batch_size=torch.Size([num_envs]))
        self.cfg = base.replace(max_obs_tasks=max_obs_tasks)
        self.num_envs = num_envs
        self.num_agents = self.cfg.num_agents
        self.max_obs_tasks = max_obs_tasks
        self.max_global_tasks = max_global_tasks
        self.strict = bool(strict)
        self.group_map = {GROUP: [f"uav_{i}" for i in range(self.num_agents)]}
        self.sim = SwarmEnv(self.cfg, num_envs=num_envs, seed=seed)
        self._agent_batch = torch.Size([num_envs, self.num_agents])
        self._make_specs()

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        e, n, k = self.num_envs, self.num_agents, self.max_obs_tasks
        d = flat.obs_dim(k)
        s = flat.state_dim(n, self.max_global_tasks)
        agent_info = Composite(
            free=Categorical(n=2, shape=(e, n), dtype=torch.bool),
            in_service=Categorical(n=2, shape=(e, n), dtype=torch.bool),
            shape=(e, n),
        )
        info = Composite(
            {
                key: Unbounded(shape=(e,), dtype=torch.float32)
                for key in ("dropped_obs_tasks", "dropped_global_tasks", *EPISODE_KEYS)
            },
            shape=(e,),
        )
        self.observation_spec = Composite(
            {
                GROUP: Composite(
                    observation=Unbounded(shape=(e, n, d), dtype=torch.float32),
                    action_mask=Binary(n=k + 1, shape=(e, n, k + 1), dtype=torch.bool),
                    info=agent_info,
                    shape=(e, n),
                ),
                "state": Unbounded(shape=(e, s), dtype=torch.float32),
                "info": info,
            },
            shape=(e,),
        )
        self.action_spec = Composite(
            {
                GROUP: Composite(
                    action=Categorical(n=k + 1, shape=(e, n), dtype=torch.long), shape=(e, n)
                )
            },
            shape=(e,),
        )
        self.reward_spec = Composite(
            {GROUP: Composite(reward=Unbounded(shape=(e, n, 1)), shape=(e, n))}, shape=(e,)
        )
        self.done_spec = Composite(
            done=Categorical(n=2, shape=(e, 1), dtype=torch.bool),
            terminated=Categorical(n=2, shape=(e, 1), dtype=torch.bool),
            truncated=Categorical(n=2, shape=(e, 1), dtype=torch.bool),
            shape=(e,),
        )

    # ------------------------------------------------------------------ episode
    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self.sim._next_seed = int(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if tensordict is not None and "_reset" in tensordict.keys():
            part = tensordict.get("_reset").reshape(self.num_envs, -1).any(-1)  # [E]
            if not bool(part.all()):
                raise ValueError(
                    "the envs of a batch share the horizon and reset together: "
                    f"_reset must be all True, got {int(part.sum())} of {self.num_envs}"
                )
        obs = self.sim.reset()
        dropped_obs = self.sim.metrics.sums["dropped"].float()  # drops of the reset obs
        flags = {
            key: torch.zeros(self.num_envs, 1, dtype=torch.bool)
            for key in ("done", "terminated", "truncated")
        }
        return self._observation(obs, dropped_obs, None, flags)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get((GROUP, "action"))  # [E, N]
        if actions.shape != (self.num_envs, self.num_agents):  # one-hot or wrong batch
            raise ValueError(
                f"('{GROUP}', 'action') must have shape {[self.num_envs, self.num_agents]} "
                f"(categorical indices), got {list(actions.shape)}"
            )
        out_of_range = (actions < 0) | (actions > self.max_obs_tasks)  # [E, N]
        if bool(out_of_range.any()):
            ei, ai = (int(v) for v in out_of_range.nonzero()[0])
            raise ValueError(
                f"action {int(actions[ei, ai])} of env {ei} agent {ai} is out of range "
                f"[0, {self.max_obs_tasks}]"
            )
        allowed = self._mask.gather(-1, actions.unsqueeze(-1)).squeeze(-1)  # [E, N]
        if not bool(allowed.all()):
            if self.strict:
                ei, ai = (int(v) for v in (~allowed).nonzero()[0])
                ok = self._mask[ei, ai].nonzero().flatten().tolist()
                raise ValueError(
                    f"action {int(actions[ei, ai])} of env {ei} agent {ai} is masked out: "
                    f"allowed {ok}"
                )
            # a committed agent's choice is ignored by SwarmEnv; a free agent's choice of
            # an empty slot becomes idle: both are the no-op 0 (eq. 3)
            actions = torch.where(allowed, actions, torch.zeros_like(actions))
        obs, reward, done, info = self.sim.step(actions)
        done = done.unsqueeze(-1)  # [E, 1]
        flags = {"done": done, "truncated": done.clone(), "terminated": torch.zeros_like(done)}
        return self._observation(obs, info["dropped_obs_tasks"].float(), reward, flags)

    def _observation(
        self,
        obs: dict[str, torch.Tensor],
        dropped_obs: torch.Tensor,
        reward: torch.Tensor | None,
        flags: dict[str, torch.Tensor],
    ) -> TensorDictBase:
        """The output TensorDict of a reset (``reward`` None) or a step, keys in the order
        of the specs' docstring table, then the done ``flags``.

        Every tensor is fresh (a caller may keep the TensorDicts of earlier steps, as
        ``rollout`` does); the TensorDicts are built without validation, as their shapes
        are the specs' by construction (``check_env_specs`` in the tests)."""
        # [E, N, D], [E, N, K+1], [E, S], [E]: one compiled pass from the observation
        local, mask, state, dropped_global = flat.views(
            obs, self.max_obs_tasks, self.max_global_tasks
        )
        self._mask = mask
        self.full_action_spec[GROUP, "action"].update_mask(mask)
        # every episode metric in one [M, E] stack: one nan_to_num and one cast for all
        metrics = self.sim.episode_metrics()
        values = torch.nan_to_num(torch.stack(list(metrics.values())), nan=UNDEFINED).float()
        info = {"dropped_obs_tasks": dropped_obs, "dropped_global_tasks": dropped_global.float()}
        info.update(zip((f"episode_{key}" for key in metrics), values.unbind(0), strict=True))
        new, agent_batch = TensorDict._new_unsafe, self._agent_batch
        agents = {
            "observation": local,
            "action_mask": mask,
            "info": new(
                {"free": obs["free"], "in_service": obs["in_service"]},
                batch_size=agent_batch,
                device=self.device,
            ),
        }
        if reward is not None:
            agents["reward"] = reward.unsqueeze(-1)  # [E, N, 1]
        root = {
            GROUP: new(agents, batch_size=agent_batch, device=self.device),
            "state": state,
            "info": new(info, batch_size=self.batch_size, device=self.device),
            **flags,
        }
        return new(root, batch_size=self.batch_size, device=self.device)
