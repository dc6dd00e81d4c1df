"""PettingZoo ``ParallelEnv`` adapter around a single (``num_envs=1``) :class:`SwarmEnv`.

Agents are ``"uav_0" .. "uav_{N-1}"``; all act at every step and all leave together when
the episode is truncated at the horizon (there is no termination). K = ``max_obs_tasks``.

Two observation conventions (``observation=``):

* ``"dict"`` (default, PettingZoo's action-masking convention): each agent's observation is
  ``{"observation": Box, "action_mask": Box}``.
* ``"box"`` (the convention of SuperSuit's observation wrappers and of SB3-style
  vectorisation, ``supersuit.pettingzoo_env_to_vec_env_v1``): the observation is the flat
  ``Box`` alone and the action mask is ``infos[agent]["action_mask"]``.

Spaces (per agent)
==================

==================================  ================================  ========================
entry                               space                             meaning
==================================  ================================  ========================
``obs["observation"]``, or the obs  ``Box(float32, (6 + 12K,))``      flat local star graph
itself in ``"box"`` mode
``obs["action_mask"]``, or          ``Box(0, 1, (K + 1,), int8)``     1 where the action is
``infos[agent]["action_mask"]``                                       allowed
action                              ``Discrete(K + 1)``               0 = idle (fly home),
                                                                      k = task slot k-1 of
                                                                      the observation (eq. 3)
``state()``                         ``Box(float32, (N (6 + 12K),))``  all agents' observations
==================================  ================================  ========================

The layout of the flat observation is written once in :mod:`stagrl.env.flat`::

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
ignores its choice until the task completes or disappears. An action the mask forbids is
the no-op 0 (as the wrapped env ignores a committed agent's choice), so libraries that
sample without the mask (TorchRL's ``PettingZooWrapper`` random play) run as they come;
``strict=True`` makes it a ``ValueError`` (for debugging a policy). An action outside
``[0, K]`` or not an integer always is one. ``sample()`` without a mask is always legal:
in ``"dict"`` mode each agent has its own space, which draws among the actions that
agent's current mask allows (so unmasked random play, as in PettingZoo's seed test, is
legal); in ``"box"`` mode one space object serves every agent (as a vectorised env's
single ``action_space`` does), and it draws among the actions allowed to *every* live
agent (0 always is). Masked random play passes each agent's own mask:
``space.sample(mask=infos[agent]["action_mask"])``.

Infos (per agent, the same flat keys at every step, numeric scalars only, so TorchRL's
``PettingZooWrapper`` and PettingZoo's seed test can read and compare them):
``dropped_obs_tasks`` (int), ``free`` (bool), ``in_service`` (bool), ``target`` (episode
task id, -1 none), ``episode_over`` (bool, True at the last step) and ``episode_<metric>``
for every metric of :meth:`SwarmEnv.episode_metrics` (``episode_tcr``, ``episode_art``, ...)
as floats, the episode so far; a metric that is undefined so far (TCR before any task
completed or expired, ART before any completion) is :data:`stagrl.env.metrics.UNDEFINED`
(-1.0, never NaN: it compares equal to itself). In ``"box"`` mode the infos also hold
``action_mask`` (``int8 [K + 1]`` array).

Constructors: :func:`parallel_env` (this ``ParallelEnv``), :func:`raw_env` (the AEC view,
PettingZoo's ``parallel_to_aec`` conversion, agents acting in turn within a step) and
:func:`env` (``raw_env`` with PettingZoo's order-enforcing wrapper), all with the same
arguments. ``render_mode``: ``"rgb_array"`` (``render()`` returns the frame) or
``"human"`` (shows it in a matplotlib window where an interactive backend exists, else
nothing; ``render()`` returns ``None``).

Seeding: ``reset(seed=s)`` starts the episode that ``SwarmEnv.reset(seed=s)`` starts (same
seed, identical episode); ``reset()`` without a seed moves on to the next seed.
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec_wrapper
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

from stagrl.config import ScenarioConfig
from stagrl.env import flat
from stagrl.env.flat import BOUND_SLACK, SLOT_FEATURES
from stagrl.env.metrics import flat_episode_info
from stagrl.env.swarm_env import SwarmEnv

RENDER_MODES = ("rgb_array", "human")
# matplotlib backends without a window: "human" rendering draws nothing there
HEADLESS_BACKENDS = ("agg", "pdf", "pgf", "ps", "svg", "cairo", "template")
OBSERVATION_MODES = ("dict", "box")

__all__ = [
    "BOUND_SLACK",
    "OBSERVATION_MODES",
    "SLOT_FEATURES",
    "SwarmParallelEnv",
    "env",
    "parallel_env",
    "raw_env",
]


class _MaskedDiscrete(spaces.Discrete):
    """``Discrete`` whose ``sample()`` without a mask uses ``current_mask()``: one agent's
    current action mask, or (one space for all agents) what every live agent may take."""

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
        observation: str = "dict",
        strict: bool = False,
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
        if observation not in OBSERVATION_MODES:
            raise ValueError(f"observation must be one of {OBSERVATION_MODES}, got {observation!r}")
        if seed is not None and (not isinstance(seed, int | np.integer) or isinstance(seed, bool)):
            raise ValueError(f"seed must be None or an integer, got {seed!r}")
        base = config if config is not None else ScenarioConfig()
        if not isinstance(base, ScenarioConfig):
            raise ValueError(f"config must be a ScenarioConfig, got {type(base).__name__}")
        self.cfg = base.replace(max_obs_tasks=max_obs_tasks)
        self.max_obs_tasks = max_obs_tasks
        self.render_mode = render_mode
        self.observation_mode = observation
        self.strict = bool(strict)
        if seed is None:  # unseeded: an arbitrary episode sequence, as in gymnasium
            seed = int(np.random.SeedSequence().generate_state(1)[0] >> 1)
        self.env = SwarmEnv(self.cfg, num_envs=1, seed=int(seed))
        self.num_uavs = self.cfg.num_agents
        self.possible_agents = [f"uav_{i}" for i in range(self.num_uavs)]
        self.agents: list[str] = []
        self._index = {name: i for i, name in enumerate(self.possible_agents)}
        self.obs_dim = flat.obs_dim(max_obs_tasks)
        low, high = flat.obs_bounds(self.cfg, max_obs_tasks)
        box = spaces.Box(low, high, dtype=np.float32)
        mask_box = spaces.Box(0, 1, (max_obs_tasks + 1,), dtype=np.int8)
        if observation == "dict":
            self.observation_spaces = {
                name: spaces.Dict({"observation": box, "action_mask": mask_box})
                for name in self.possible_agents
            }
            self.action_spaces = {
                name: _MaskedDiscrete(max_obs_tasks + 1, self._mask_getter(i))
                for i, name in enumerate(self.possible_agents)
            }
        else:  # one space object for all agents, as a vectorised env has
            shared = _MaskedDiscrete(max_obs_tasks + 1, self._common_mask)
            self.observation_spaces = dict.fromkeys(self.possible_agents, box)
            self.action_spaces = dict.fromkeys(self.possible_agents, shared)
        self.state_space = spaces.Box(
            np.tile(low, self.num_uavs), np.tile(high, self.num_uavs), dtype=np.float32
        )
        self._flat: np.ndarray | None = None  # [N, obs_dim] last observations
        self._mask: np.ndarray | None = None  # [N, K + 1] int8 last action masks
        self._renderer = None
        self._window = None  # matplotlib figure of "human" rendering

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        return self.action_spaces[agent]

    def _mask_getter(self, i: int) -> Callable[[], np.ndarray | None]:
        return lambda: None if self._mask is None else self._mask[i]

    def _common_mask(self) -> np.ndarray | None:
        """``[K + 1]`` int8: the actions every live agent may take (0 always)."""
        if self._mask is None:
            return None
        live = [self._index[a] for a in self.agents] or list(range(self.num_uavs))
        return self._mask[live].min(axis=0)

    # ------------------------------------------------------------------ episode
    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, dict[str, np.ndarray] | np.ndarray], dict[str, dict]]:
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
            if not 0 <= a <= self.max_obs_tasks:
                raise ValueError(f"action {a} of {agent} is out of range [0, {self.max_obs_tasks}]")
            if not self._mask[i, a]:
                if self.strict:
                    allowed = np.flatnonzero(self._mask[i]).tolist()
                    why = "" if len(allowed) > 1 else " (agent is committed or sees no task)"
                    raise ValueError(f"action {a} of {agent} is masked out: allowed {allowed}{why}")
                a = 0  # ignored, as SwarmEnv ignores a committed agent's choice (eq. 3)
            joint[i] = a
        return joint

    # ------------------------------------------------------------------ conversion
    def _convert(self, obs: dict[str, torch.Tensor]) -> dict[str, dict[str, np.ndarray]]:
        k = self.max_obs_tasks
        flat_obs = flat.local_observation(obs, k)[0].numpy()  # [N, D]
        mask = flat.action_mask(obs, k)[0].numpy().astype(np.int8)  # [N, K + 1]
        self._flat, self._mask = flat_obs, mask
        if self.observation_mode == "box":
            return {a: flat_obs[i].copy() for i, a in enumerate(self.possible_agents)}
        return {
            a: {"observation": flat_obs[i].copy(), "action_mask": mask[i].copy()}
            for i, a in enumerate(self.possible_agents)
        }

    def _infos(self, obs: dict[str, torch.Tensor], dropped: int, over: bool) -> dict[str, dict]:
        free, busy, target = (obs[key][0].tolist() for key in ("free", "in_service", "target"))
        episode = flat_episode_info(self.env.episode_metrics())
        infos = {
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
        if self.observation_mode == "box":
            for i, a in enumerate(self.possible_agents):
                infos[a]["action_mask"] = self._mask[i].copy()
        return infos

    # ------------------------------------------------------------------ extras
    def state(self) -> np.ndarray:
        """Global state ``[N * (6 + 12K)]`` float32: every agent's flat observation in order."""
        if self._flat is None:
            raise RuntimeError("call reset() before state()")
        return self._flat.reshape(-1).copy()

    def render(self) -> np.ndarray | None:
        """``[H, W, 3]`` uint8 frame of the current state in ``"rgb_array"`` mode; in
        ``"human"`` mode the frame in a window (if there is a display) and ``None``."""
        if self.render_mode is None:
            gymnasium.logger.warn(
                "render() called without a render_mode; pass "
                "render_mode='rgb_array' to parallel_env()"
            )
            return None
        if self._flat is None:
            raise RuntimeError("call reset() before render()")
        if self.render_mode == "human":
            self._show()
            return None
        return self._frame()

    def _frame(self) -> np.ndarray:
        if self._renderer is None:
            from stagrl.env.render import FrameRenderer

            self._renderer = FrameRenderer(self.cfg)
        return self._renderer.draw(self.env, 0)

    def _show(self) -> None:
        import matplotlib

        if matplotlib.get_backend().lower() in HEADLESS_BACKENDS:
            return  # no display: nothing to show
        import matplotlib.pyplot as plt

        if self._window is None:
            self._window = plt.figure("stagrl swarm")
        self._window.clf()
        self._window.figimage(self._frame())
        plt.pause(1 / self.metadata["render_fps"])

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._window is not None:
            import matplotlib.pyplot as plt

            plt.close(self._window)
            self._window = None


def parallel_env(
    config: ScenarioConfig | None = None,
    max_obs_tasks: int = 32,
    seed: int | None = None,
    render_mode: str | None = None,
    observation: str = "dict",
    strict: bool = False,
) -> SwarmParallelEnv:
    """The swarm scenario ``config`` (default :class:`ScenarioConfig`) as a PettingZoo
    ``ParallelEnv``.

    ``max_obs_tasks`` (K) fixes the observation size: the wrapped env is built with
    ``config.replace(max_obs_tasks=K)`` (whatever cap ``config`` had), so it keeps each
    agent's K nearest observed tasks and counts the rest. ``seed`` is the first episode's seed when
    ``reset()`` is called without one (``None``: an arbitrary one). ``render_mode`` is
    ``None``, ``"rgb_array"`` or ``"human"``. ``observation`` is ``"dict"`` (observation and
    action mask in one ``Dict``) or ``"box"`` (flat ``Box`` observation, action mask in the
    infos, one action space for all agents), see the module docstring. ``strict``: a
    masked-out action is a ``ValueError`` instead of the no-op 0.
    """
    return SwarmParallelEnv(
        config,
        max_obs_tasks=max_obs_tasks,
        seed=seed,
        render_mode=render_mode,
        observation=observation,
        strict=strict,
    )


def raw_env(**kwargs) -> AECEnv:
    """The AEC view of :func:`parallel_env` (same arguments): PettingZoo's
    ``parallel_to_aec`` conversion, without the order-enforcing wrapper."""
    return parallel_to_aec_wrapper(parallel_env(**kwargs))


def env(**kwargs) -> AECEnv:
    """:func:`raw_env` in PettingZoo's ``OrderEnforcingWrapper`` (same arguments), the
    ``env()`` constructor of PettingZoo's own environments."""
    return OrderEnforcingWrapper(raw_env(**kwargs))
