"""PettingZoo ``ParallelEnv`` adapter around a single (``num_envs=1``) :class:`SwarmEnv`.

Agents are ``"uav_0" .. "uav_{N-1}"``; all act at every step and all leave together when
the episode is truncated at the horizon (there is no termination). K = ``max_obs_tasks``.

Spaces (per agent)
==================

========================  ==============================  ==================================
entry                     space                           meaning
========================  ==============================  ==================================
``obs["observation"]``    ``Box(float32, (6 + 12K,))``     flat local star graph, see below
``obs["action_mask"]``    ``Box(0, 1, (K + 1,), int8)``   1 where the action is allowed
action                    ``Discrete(K + 1)``             0 = idle (fly home), k = task slot
                                                          k-1 of the observation (eq. 3)
``state()``               ``Box(float32, (N (6 + 12K),))`` all agents' observations, in order
========================  ==============================  ==================================

Layout of ``obs["observation"]`` (all entries normalised as in :mod:`stagrl.env.observation`)::

    [0:6]                 agent s_i^a = [x/L, y/L, vx/v_max, vy/v_max, psi/pi, e/e_max]
    [6 + 11j : 17 + 11j]  task slot j < K: eq. 11 [x/L, y/L, tau_req/S, tau_rem/S,
                          tau_rem/tau_req], eq. 12 [unit(p_i - p_k) (2), d/R_obs], then
                          neighbour intent [claimed, lead, nearer_free] (observation.claims)
    [6 + 11K + j]          1.0 if slot j holds an observed task, else 0.0 (features are 0)

with L the world side, S = max(deadline_max, service_max) (s). Slots are ordered nearest
first; tasks beyond the K nearest are dropped, and the wrapped env counts them (the total
over all agents this step is ``infos[agent]["dropped_obs_tasks"]``). The Box bounds are the
analytic ranges of each feature (ratios and times from the config's deadline and service
ranges) widened by ``BOUND_SLACK`` to absorb float32 rounding.

Action mask: a *free* agent (no committed task) may take 0 or any slot it observes; a
*committed* agent (travelling to or serving a task) has only 0 allowed, because the env
ignores its choice until the task completes or disappears. Any action the mask forbids is
a ``ValueError``. ``action_space(agent).sample()`` without a mask draws among the actions
the current mask allows, so unmasked random play (as in PettingZoo's seed test) is legal.

Infos (per agent, the same flat keys at every step, numeric scalars only, so TorchRL's
``PettingZooWrapper`` and PettingZoo's seed test can read and compare them):
``dropped_obs_tasks`` (int), ``free`` (bool), ``in_service`` (bool), ``target`` (episode
task id, -1 none), ``episode_over`` (bool, True at the last step) and ``episode_<metric>``
for every metric of :meth:`SwarmEnv.episode_metrics` (``episode_tcr``, ``episode_art``, ...)
as floats, the episode so far; a metric that is undefined so far (TCR before any task
completed or expired, ART before any completion) is :data:`stagrl.env.metrics.UNDEFINED`
(-1.0, never NaN: it compares equal to itself).

Seeding: ``reset(seed=s)`` starts the episode that ``SwarmEnv.reset(seed=s)`` starts (same
seed, identical episode); ``reset()`` without a seed moves on to the next seed.
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from stagrl.config import ScenarioConfig
from stagrl.env.metrics import flat_episode_info
from stagrl.env.observation import AGENT_FEATURES, CLAIM_FEATURES, EDGE_FEATURES, TASK_FEATURES
from stagrl.env.swarm_env import SwarmEnv

SLOT_FEATURES = TASK_FEATURES + EDGE_FEATURES + CLAIM_FEATURES  # 11 per observed-task slot
BOUND_SLACK = 1e-3  # widening of every Box bound (float32 rounding of times and distances)
RENDER_MODES = ("rgb_array",)


class _MaskedDiscrete(spaces.Discrete):
    """``Discrete`` whose ``sample()`` without a mask uses the agent's current action mask."""

    def __init__(self, n: int, current_mask: Callable[[], np.ndarray | None]) -> None:
        super().__init__(n)
        self._current_mask = current_mask

    def sample(self, mask: np.ndarray | None = None, probability: np.ndarray | None = None):
        if probability is not None:
            return super().sample(mask=mask, probability=probability)
        return super().sample(mask=self._current_mask() if mask is None else mask)


class SwarmParallelEnv(ParallelEnv):
    """The swarm as a PettingZoo parallel env (see the module docstring for the spaces)."""

    metadata = {
        "name": "stagrl_swarm_v0",
        "render_modes": list(RENDER_MODES),
        "render_fps": 8,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        config: ScenarioConfig | None = None,
        max_obs_tasks: int = 32,
        seed: int | None = None,
        render_mode: str | None = None,
    ) -> None:
        if (
            not isinstance(max_obs_tasks, int)
            or isinstance(max_obs_tasks, bool)
            or max_obs_tasks <= 0
        ):
            raise ValueError(f"max_obs_tasks must be a positive integer, got {max_obs_tasks!r}")
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(
                f"render_mode must be None or one of {RENDER_MODES}, got {render_mode!r}"
            )
        if seed is not None and (not isinstance(seed, int | np.integer) or isinstance(seed, bool)):
            raise ValueError(f"seed must be None or an integer, got {seed!r}")
        base = config if config is not None else ScenarioConfig()
        if not isinstance(base, ScenarioConfig):
            raise ValueError(f"config must be a ScenarioConfig, got {type(base).__name__}")
        self.cfg = base.replace(max_obs_tasks=max_obs_tasks)
        self.max_obs_tasks = max_obs_tasks
        self.render_mode = render_mode
        if seed is None:  # unseeded: an arbitrary episode sequence, as in gymnasium
            seed = int(np.random.SeedSequence().generate_state(1)[0] >> 1)
        self.env = SwarmEnv(self.cfg, num_envs=1, seed=int(seed))
        self.num_uavs = self.cfg.num_agents
        self.possible_agents = [f"uav_{i}" for i in range(self.num_uavs)]
        self.agents: list[str] = []
        self._index = {name: i for i, name in enumerate(self.possible_agents)}
        self.obs_dim = AGENT_FEATURES + max_obs_tasks * (SLOT_FEATURES + 1)
        low, high = self._bounds()
        self.observation_spaces = {
            name: spaces.Dict(
                {
                    "observation": spaces.Box(low, high, dtype=np.float32),
                    "action_mask": spaces.Box(0, 1, (max_obs_tasks + 1,), dtype=np.int8),
                }
            )
            for name in self.possible_agents
        }
        self.action_spaces = {
            name: _MaskedDiscrete(max_obs_tasks + 1, self._mask_getter(i))
            for i, name in enumerate(self.possible_agents)
        }
        self.state_space = spaces.Box(
            np.tile(low, self.num_uavs), np.tile(high, self.num_uavs), dtype=np.float32
        )
        self._flat: np.ndarray | None = None  # [N, obs_dim] last observations
        self._mask: np.ndarray | None = None  # [N, K + 1] int8 last action masks
        self._renderer = None

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> spaces.Dict:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        return self.action_spaces[agent]

    def _mask_getter(self, i: int) -> Callable[[], np.ndarray | None]:
        return lambda: None if self._mask is None else self._mask[i]

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        cfg, k = self.cfg, self.max_obs_tasks
        scale = max(cfg.deadline_max, cfg.service_max)  # SwarmEnv.time_scale
        agent_lo = [0.0, 0.0, -1.0, -1.0, -1.0, 0.0]
        agent_hi = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
        # tau_rem of an observed (unstarted, unexpired) task is in [0, deadline_max]
        slot_lo = [0.0, 0.0, 0.0, 0.0, 0.0, -1.0, -1.0, 0.0, 0.0, -1.0, 0.0]
        slot_hi = [
            1.0,
            1.0,
            cfg.service_max / scale,
            cfg.deadline_max / scale,
            cfg.deadline_max / cfg.service_min,
            1.0,
            1.0,
            1.0,
            1.0,
            1.0,
            1.0,
        ]
        low = np.array(agent_lo + slot_lo * k + [0.0] * k, dtype=np.float64) - BOUND_SLACK
        high = np.array(agent_hi + slot_hi * k + [1.0] * k, dtype=np.float64) + BOUND_SLACK
        return low.astype(np.float32), high.astype(np.float32)

    # ------------------------------------------------------------------ episode
    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, dict]]:
        """Start an episode (seed ``seed``, or the next seed); returns ``(obs, infos)``."""
        obs = self.env.reset(seed=seed)
        self.agents = list(self.possible_agents)
        dropped = int(self.env.metrics.sums["dropped"][0])  # drops of the reset observation
        return self._convert(obs), self._infos(obs, dropped, False)

    def step(self, actions: dict[str, int]):
        """Advance one step. ``actions`` maps every live agent to an allowed action.

        Returns ``(obs, rewards, terminations, truncations, infos)``, dicts over the agents
        that were live; rewards are eq. 7 per agent. At the horizon every agent is
        truncated and ``agents`` becomes empty.
        """
        if not self.agents:
            raise RuntimeError("no live agents: the episode is over or reset() was not called")
        joint = self._check_actions(actions)
        obs, reward, done, info = self.env.step(torch.from_numpy(joint).unsqueeze(0))
        over = bool(done[0])
        live = self.agents
        rewards = {a: float(reward[0, self._index[a]]) for a in live}
        terminations = dict.fromkeys(live, False)
        truncations = dict.fromkeys(live, over)
        observations = self._convert(obs)
        infos = self._infos(obs, int(info["dropped_obs_tasks"][0]), over)
        if over:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def _check_actions(self, actions: dict[str, int]) -> np.ndarray:
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict agent -> int, got {type(actions).__name__}")
        if set(actions) != set(self.agents):
            missing = sorted(set(self.agents) - set(actions), key=self._index.get)
            extra = sorted(set(actions) - set(self.agents), key=str)
            raise ValueError(
                f"actions must cover exactly the live agents: missing {missing}, unexpected {extra}"
            )
        joint = np.zeros(self.num_uavs, dtype=np.int64)
        for agent, act in actions.items():
            a = np.asarray(act)
            if a.shape != () or not np.issubdtype(a.dtype, np.integer):
                raise ValueError(
                    f"action of {agent} must be an integer scalar, "
                    f"got {act!r} (dtype {a.dtype}, shape {a.shape})"
                )
            i, a = self._index[agent], int(a)
            if not (0 <= a <= self.max_obs_tasks and self._mask[i, a]):
                allowed = np.flatnonzero(self._mask[i]).tolist()
                why = "" if len(allowed) > 1 else " (agent is committed or sees no task)"
                raise ValueError(f"action {a} of {agent} is masked out: allowed {allowed}{why}")
            joint[i] = a
        return joint

    # ------------------------------------------------------------------ conversion
    def _convert(self, obs: dict[str, torch.Tensor]) -> dict[str, dict[str, np.ndarray]]:
        n, k = self.num_uavs, self.max_obs_tasks
        seen = obs["task_mask"][0].numpy()  # [N, K'] (K' <= K)
        kk = seen.shape[1]
        slots = np.zeros((n, k, SLOT_FEATURES), dtype=np.float32)  # [N, K, 11]
        slots[:, :kk, :TASK_FEATURES] = obs["tasks"][0].numpy()
        slots[:, :kk, TASK_FEATURES : TASK_FEATURES + EDGE_FEATURES] = obs["edges"][0].numpy()
        slots[:, :kk, TASK_FEATURES + EDGE_FEATURES :] = obs["claims"][0].numpy()
        present = np.zeros((n, k), dtype=np.float32)  # [N, K]
        present[:, :kk] = seen
        flat = np.concatenate(
            [
                obs["agent"][0].numpy().astype(np.float32),
                slots.reshape(n, k * SLOT_FEATURES),
                present,
            ],
            axis=1,
        )  # [N, D]
        mask = np.zeros((n, k + 1), dtype=np.int8)  # [N, K + 1]
        mask[:, 0] = 1
        free = obs["free"][0].numpy()  # [N]
        mask[:, 1 : kk + 1] = seen & free[:, None]
        self._flat, self._mask = flat, mask
        return {
            a: {"observation": flat[i].copy(), "action_mask": mask[i].copy()}
            for i, a in enumerate(self.possible_agents)
        }

    def _infos(self, obs: dict[str, torch.Tensor], dropped: int, over: bool) -> dict[str, dict]:
        free, busy, target = (obs[key][0].tolist() for key in ("free", "in_service", "target"))
        episode = flat_episode_info(self.env.episode_metrics())
        return {
            a: {
                "dropped_obs_tasks": dropped,
                "free": free[i],
                "in_service": busy[i],
                "target": target[i],
                "episode_over": over,
                **episode,
            }
            for i, a in enumerate(self.possible_agents)
        }

    # ------------------------------------------------------------------ extras
    def state(self) -> np.ndarray:
        """Global state ``[N * (6 + 9K)]`` float32: every agent's flat observation in order."""
        if self._flat is None:
            raise RuntimeError("call reset() before state()")
        return self._flat.reshape(-1).copy()

    def render(self) -> np.ndarray | None:
        """``[H, W, 3]`` uint8 frame of the current state in ``"rgb_array"`` mode."""
        if self.render_mode is None:
            gymnasium.logger.warn(
                "render() called without a render_mode; pass "
                "render_mode='rgb_array' to parallel_env()"
            )
            return None
        if self._flat is None:
            raise RuntimeError("call reset() before render()")
        if self._renderer is None:
            from stagrl.env.render import FrameRenderer

            self._renderer = FrameRenderer(self.cfg)
        return self._renderer.draw(self.env, 0)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def parallel_env(
    config: ScenarioConfig | None = None,
    max_obs_tasks: int = 32,
    seed: int | None = None,
    render_mode: str | None = None,
) -> SwarmParallelEnv:
    """The swarm scenario ``config`` (default :class:`ScenarioConfig`) as a PettingZoo
    ``ParallelEnv``.

    ``max_obs_tasks`` (K) fixes the observation size: the wrapped env is built with
    ``config.replace(max_obs_tasks=K)`` (whatever cap ``config`` had), so it keeps each
    agent's K nearest observed tasks and counts the rest. ``seed`` is the first episode's seed when
    ``reset()`` is called without one (``None``: an arbitrary one). ``render_mode`` is
    ``None`` or ``"rgb_array"``.
    """
    return SwarmParallelEnv(config, max_obs_tasks=max_obs_tasks, seed=seed, render_mode=render_mode)
