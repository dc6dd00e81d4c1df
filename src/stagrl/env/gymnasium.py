"""A Gymnasium single-agent view of the swarm: one agent decides, the others follow an allocator.

:class:`SwarmGymEnv` plays one :class:`SwarmEnv` episode (``num_envs=1``) in which agent
``agent`` takes the Gymnasium action and every other agent acts as the registered
allocator ``others`` (any ``"local"``, online policy of :data:`stagrl.policies.POLICIES`,
default ``greedy``) would. It is the view for single-agent RL libraries (SB3, CleanRL)
and for asking how much one learned agent adds to a swarm of heuristics.

==========================  ================================  ==============================
entry                       space                             meaning
==========================  ================================  ==============================
``obs["observation"]``      ``Box(float32, (6 + 12K,))``      the agent's flat local star
                                                              graph (:mod:`stagrl.env.flat`,
                                                              PettingZoo's layout)
``obs["action_mask"]``      ``Box(0, 1, (K + 1,), int8)``     1 where the action is allowed
action                      ``Discrete(K + 1)``               0 = idle, k = slot k-1 (eq. 3)
reward                      float                             the agent's eq. 7 reward
==========================  ================================  ==============================

``terminated`` is always False; ``truncated`` is True at the horizon. Infos: the flat
numeric ones of the PettingZoo adapter for this agent (``free``, ``in_service``,
``target``, ``dropped_obs_tasks``, ``episode_<metric>`` of the whole swarm so far, -1 where
undefined). A masked-out action is the no-op 0, as in the PettingZoo and TorchRL adapters
(``strict=True``: a ``ValueError``). ``reset(seed=s)`` plays the episode that
``SwarmEnv.reset(seed=s)`` starts; ``reset()`` draws the next seed from the env's
``np_random`` (so a seeded first reset fixes every later episode).

Importing this module registers the id :data:`ENV_ID` (``gymnasium.make("stagrl/Swarm-v0",
others="least-slack", max_obs_tasks=16)``, with the constructor's arguments).
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces

from stagrl.config import ScenarioConfig
from stagrl.env import flat
from stagrl.env.metrics import flat_episode_info
from stagrl.env.swarm_env import SwarmEnv
from stagrl.utils import is_int

ENV_ID = "stagrl/Swarm-v0"


class SwarmGymEnv(gymnasium.Env):
    """One agent of the swarm as a Gymnasium env (spaces in the module docstring).

    Args:
        config: the scenario (default :class:`ScenarioConfig`); its ``max_obs_tasks`` is
            replaced by ``max_obs_tasks``.
        agent: index of the agent that takes the Gymnasium action.
        others: registry name of the allocator the other agents follow.
        max_obs_tasks: K, observed-task slots.
        render_mode: ``None`` or ``"rgb_array"``.
        strict: a masked-out action is a ``ValueError`` instead of the no-op 0.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(
        self,
        config: ScenarioConfig | None = None,
        agent: int = 0,
        others: str = "greedy",
        max_obs_tasks: int = 32,
        render_mode: str | None = None,
        strict: bool = False,
    ) -> None:
        from stagrl.policies import make_policy

        base = config if config is not None else ScenarioConfig()
        if not isinstance(base, ScenarioConfig):
            raise ValueError(f"config must be a ScenarioConfig, got {type(base).__name__}")
        if not is_int(max_obs_tasks) or max_obs_tasks <= 0:
            raise ValueError(f"max_obs_tasks must be a positive integer, got {max_obs_tasks!r}")
        if not is_int(agent) or not 0 <= agent < base.num_agents:
            raise ValueError(f"agent must be in [0, {base.num_agents}), got {agent!r}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.cfg = base.replace(max_obs_tasks=max_obs_tasks)
        self.others = make_policy(others, self.cfg)
        if self.others.mode != "local" or self.others.offline:
            raise ValueError(
                f"others must be an online allocator with local actions (eq. 3), got {others!r}"
            )
        self.agent, self.max_obs_tasks = int(agent), max_obs_tasks
        self.render_mode, self.strict = render_mode, bool(strict)
        self.sim = SwarmEnv(self.others.env_config(self.cfg), num_envs=1, seed=0)
        low, high = flat.obs_bounds(self.cfg, max_obs_tasks)
        self.observation_space = spaces.Dict(
            {
                "observation": spaces.Box(low, high, dtype=np.float32),
                "action_mask": spaces.Box(0, 1, (max_obs_tasks + 1,), dtype=np.int8),
            }
        )
        self.action_space = spaces.Discrete(max_obs_tasks + 1)
        self._obs: dict[str, torch.Tensor] | None = None  # the SwarmEnv observation
        self._mask: np.ndarray | None = None  # [K + 1] int8, the agent's mask
        self._renderer = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None:  # the next episode of the env's seeded stream
            seed = int(self.np_random.integers(0, 2**31 - 1))
        self._obs = self.sim.reset(seed=int(seed))
        self.others.reset(1, [int(seed)])
        dropped = int(self.sim.metrics.sums["dropped"][0])
        return self._convert(), self._info(dropped)

    def step(self, action: Any):
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action)
        if a.shape != () or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"action must be an integer scalar, got {action!r}")
        a = int(a)
        if not 0 <= a <= self.max_obs_tasks:
            raise ValueError(f"action {a} is out of range [0, {self.max_obs_tasks}]")
        if not self._mask[a]:
            if self.strict:
                allowed = np.flatnonzero(self._mask).tolist()
                raise ValueError(f"action {a} is masked out: allowed {allowed}")
            a = 0  # ignored, as SwarmEnv ignores a committed agent's choice (eq. 3)
        actions = self.others.act(self._obs).clone()  # [1, N]
        actions[0, self.agent] = a
        self._obs, reward, done, info = self.sim.step(actions)
        dropped = int(info["dropped_obs_tasks"][0])
        over = bool(done[0])
        return self._convert(), float(reward[0, self.agent]), False, over, self._info(dropped)

    def _convert(self) -> dict[str, np.ndarray]:
        k, i = self.max_obs_tasks, self.agent
        local = flat.local_observation(self._obs, k)[0, i].numpy()  # [D]
        self._mask = flat.action_mask(self._obs, k)[0, i].numpy().astype(np.int8)  # [K + 1]
        return {"observation": local, "action_mask": self._mask.copy()}

    def _info(self, dropped: int) -> dict[str, Any]:
        obs, i = self._obs, self.agent
        return {
            "dropped_obs_tasks": dropped,
            "free": bool(obs["free"][0, i]),
            "in_service": bool(obs["in_service"][0, i]),
            "target": int(obs["target"][0, i]),
            **flat_episode_info(self.sim.episode_metrics()),
        }

    def render(self) -> np.ndarray | None:
        """``[H, W, 3]`` uint8 frame in ``"rgb_array"`` mode (else ``None``)."""
        if self.render_mode is None:
            return None
        if self._obs is None:
            raise RuntimeError("call reset() before render()")
        if self._renderer is None:
            from stagrl.env.render import FrameRenderer

            self._renderer = FrameRenderer(self.cfg)
        return self._renderer.draw(self.sim, 0)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point=f"{__name__}:SwarmGymEnv")
