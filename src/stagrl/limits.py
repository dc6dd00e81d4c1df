"""What a run will cost, estimated from its configs before anything is allocated, and the
bounds that follow from it.

Every command checks its sizes here first, so a run that cannot finish on this machine is
refused at once with one line that gives the estimate, instead of failing after minutes
with an allocator error or running for years without a word.

Memory (:func:`env_bytes`, :func:`rollout_bytes`, :func:`replay_bytes`) is the sum of the
largest tensors a batch of E episodes holds at once, from the scenario's sizes:

- M, the task slots of an episode: at most ``peak rate x horizon x dt`` tasks plus a
  six-sigma Poisson margin (the task table and the episode sampler: ~100 B a task);
- A, the tasks open at once: a task is open at most ``deadline_max + service_max``
  seconds, so ``A <= min(M, peak rate x (deadline_max + service_max))`` (Little's law);
- the agent-pair tensors of the communication graph ``[E, N, N]`` (~16 B a pair), the
  agent-task tensors of the observation and the allocators ``[E, N, A]`` (~32 B a pair)
  and the observation itself (:data:`stagrl.env.observation.OBS_SPEC`, its exact widths).

The limit is :func:`memory_limit`: 80% of the memory available when the command starts
(``MemAvailable``), or ``STAGRL_MAX_MEMORY_GB`` when set. Time is bounded by the
simulated work: agent-steps = episodes x horizon x N, refused above one week at the
simulator's best measured rate, :data:`AGENT_STEPS_PER_S` (docs/studies/15), so
a refused run could not have finished in a week on any machine we measured.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping
from typing import Any

from stagrl.config import ScenarioConfig
from stagrl.env.observation import OBS_SPEC

GIB = 1024**3
MEMORY_FRACTION = 0.8  # of MemAvailable: leave room for the interpreter, torch and the OS
MEMORY_ENV = "STAGRL_MAX_MEMORY_GB"
# simulator throughput with greedy actions at E = 256 (docs/studies/15: 1.5-1.6 M):
# the fastest any command simulates, so a time estimate from it is a lower bound
AGENT_STEPS_PER_S = 1.5e6
MAX_SECONDS = 7 * 24 * 3600.0  # one week
TASK_BYTES = 100  # task table [E, M] (8 fields) and the episode sampler's arrays
PAIR_BYTES = 16  # [E, N, N]: dx, dy, distance, adjacency
AGENT_TASK_BYTES = 32  # [E, N, A]: distances, costs, masks of observation and allocators
AGENT_BYTES = 256  # [E, N] state, actions, rewards, metrics
RECORD_BYTES = 8 * 16  # per evaluated episode: ~16 float64 metrics
PARAM_COPIES = 6  # weights, gradients, Adam's two moments and MADDPG's two target nets
ACTIVATION_COPIES = 2  # a forward's activations kept for the backward
ACTIVATION_TASKS = 16  # tasks an agent's star graph holds at once (a low estimate)
MAX_TASKS = 1e30  # task_slots' cap: far above any size that fits, below float overflow


def task_slots(config: ScenarioConfig) -> tuple[int, int]:
    """``(M, A)``: task slots of one episode (an upper estimate) and tasks open at once."""
    peak = max(config.rate_at(0.0), config.rate_at(config.horizon * config.dt))
    # capped so that any finite config gives a (refusable) estimate, never an OverflowError
    mean = min(peak * config.horizon * config.dt, MAX_TASKS)
    m = int(mean + 6.0 * math.sqrt(mean) + 2)
    a = min(m, int(min(peak * (config.deadline_max + config.service_max), MAX_TASKS) * 1.5) + 8)
    return m, a


def _in_disc(total: int, radius: float, config: ScenarioConfig) -> int:
    """Of ``total`` points spread over the world, the most one disc of ``radius`` holds
    (its expected share plus a six-sigma Poisson margin), at most ``total``."""
    share = min(1.0, math.pi * radius * radius / (config.world_size * config.world_size))
    mean = total * share
    return min(total, int(mean + 6.0 * math.sqrt(mean) + 8))


def local_slots(config: ScenarioConfig) -> int:
    """K, the task slots of the widest local observation: the tasks within the sensing
    radius, plus ``relay_hops`` comm hops with relay, of one agent (:func:`_in_disc`)."""
    _, a = task_slots(config)
    reach = config.obs_radius + (config.relay_hops or 0) * config.comm_radius
    k = _in_disc(a, reach, config)
    return k if config.max_obs_tasks is None else min(k, config.max_obs_tasks)


def obs_bytes(
    num_envs: int, config: ScenarioConfig, local_only: bool = False, dense: bool = True
) -> int:
    """Bytes of one observation of ``num_envs`` envs (:data:`OBS_SPEC` widths). ``dense``:
    K = A, every open task in every agent's slots (the bound the training engine and the
    centralised allocators' temporaries are sized by); else K = :func:`local_slots`."""
    _, a = task_slots(config)
    k = a if config.max_obs_tasks is None else min(a, config.max_obs_tasks)
    if not dense:
        k = local_slots(config)
    total = 0
    for key in OBS_SPEC:
        if key.optional or (local_only and not key.local):
            continue
        shape = key.shape(num_envs, config.num_agents, k, a)
        total += math.prod(shape) * key.dtype.itemsize
    return total


def env_bytes(num_envs: int, config: ScenarioConfig, dense: bool = True) -> int:
    """Peak bytes of E envs stepping (env state, allocator temporaries, observation).

    ``dense`` (the default, an upper bound): agent pairs ``[E, N, N]`` and agent-task
    pairs ``[E, N, A]``, as centralised allocators and the training engine hold them.
    Without it, the local path of the grid neighbour kernels: each agent's neighbours
    within ``comm_radius`` and tasks within its reach (:func:`_in_disc`,
    :func:`local_slots`), for runs whose allocators are all decentralised."""
    m, a = task_slots(config)
    n = config.num_agents
    heard = n if dense else _in_disc(n, config.comm_radius, config)
    slots = a if dense else local_slots(config)
    per_env = TASK_BYTES * m + PAIR_BYTES * n * heard + AGENT_TASK_BYTES * n * slots
    per_env += AGENT_BYTES * n
    return num_envs * per_env + 3 * obs_bytes(num_envs, config, dense=dense)


def rollout_bytes(num_envs: int, config: ScenarioConfig) -> int:
    """Bytes of a PPO rollout of E whole episodes: T observations (the actors' local and
    the critics' global keys) and the per-step actions, log-probabilities, values and
    rewards (``[T, E, N]``)."""
    per_step = obs_bytes(num_envs, config) + 24 * num_envs * config.num_agents
    return config.horizon * per_step


def replay_bytes(buffer_size: int, num_agents: int, local_dim: int, k_pad: int, state_dim: int):
    """Bytes of MADDPG's replay buffer (and of ``replay.pt`` when it is full): per joint
    transition, local input and next (float32 ``[N, D]``), action masks and next (bool
    ``[N, K_pad + 1]``), free flags and next (bool ``[N]``), global state and next
    (float32 ``[S]``), actions (int64 ``[N]``), rewards (float32 ``[N]``), done (bool)."""
    n = num_agents
    row = 2 * (4 * n * local_dim + n * (k_pad + 1) + n + 4 * state_dim) + 8 * n + 4 * n + 1
    return buffer_size * row


def count_parameters(*makers: Callable[[], Any]) -> tuple[int, int]:
    """``(parameters, widest dimension)`` of the modules ``makers`` build, built on torch's
    meta device: nothing is allocated, whatever the sizes."""
    import torch

    count, width = 0, 1
    for make in makers:
        try:
            with torch.device("meta"):
                module = make()
        except RuntimeError as exc:  # a size torch cannot even describe
            if "overflow" not in str(exc).lower():
                raise
            return 2**62, 2**62
        for p in module.parameters():
            count += p.numel()
            width = max(width, *p.shape) if p.dim() else width
    return count, width


def model_bytes(spec: Any, actor_config: Any, critic_config: Any, config: ScenarioConfig,
                num_envs: int) -> int:  # fmt: skip
    """Bytes of the models a training run holds: their parameters (with gradients,
    optimiser state and target copies) and the activations of one batch of ``num_envs``
    envs at the widest layer (a low estimate: ACTIVATION_TASKS tasks per agent)."""
    count, width = count_parameters(
        lambda: spec.make_actor(actor_config, config),
        lambda: spec.make_critic(critic_config, config),
    )
    rows = num_envs * config.num_agents * ACTIVATION_TASKS
    return 4 * (PARAM_COPIES * count + ACTIVATION_COPIES * width * rows)


def memory_limit() -> int:
    """Bytes a command may plan to use: ``STAGRL_MAX_MEMORY_GB`` GiB when set, else 80% of
    ``MemAvailable`` (of the physical memory where /proc/meminfo is missing); never more
    than the address space an ``ulimit -v`` leaves this process."""
    return _memory_limit()[0]


def _memory_limit() -> tuple[int, str]:
    """:func:`memory_limit` and what set it, for the messages."""
    text = os.environ.get(MEMORY_ENV)
    if text:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{MEMORY_ENV} must be a number of GiB > 0, got {text!r}")
        limit, why = int(value * GIB), f"{MEMORY_ENV}={text}"
    else:
        limit = int(MEMORY_FRACTION * _available_bytes())
        why = f"80% of the memory available now; {MEMORY_ENV} sets it"
    left = _address_space_left()
    if left is not None and left < limit:
        return left, "the address space that ulimit -v leaves this process"
    return limit, why


def _address_space_left() -> int | None:
    """Bytes of address space this process may still map under ``RLIMIT_AS`` (None: no
    limit, or unknown): the soft limit less the current ``VmSize``."""
    try:
        import resource

        soft, _hard = resource.getrlimit(resource.RLIMIT_AS)
        if soft == resource.RLIM_INFINITY or soft < 0:
            return None
        with open("/proc/self/status", encoding="ascii") as fh:
            size = next(int(x.split()[1]) * 1024 for x in fh if x.startswith("VmSize:"))
    except (ImportError, OSError, ValueError, StopIteration):
        return None
    return max(0, int(soft) - size)


def _available_bytes() -> int:
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 16 * GIB


def fmt_bytes(n: float) -> str:
    if n >= 1024**5:
        return f"{n / 1024**4:.2g} TiB"
    for unit, size in (("TiB", 1024**4), ("GiB", GIB), ("MiB", 1024**2)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{n / 1024:.1f} KiB"


def fmt_seconds(s: float) -> str:
    for unit, size in (("years", 365 * 86400), ("days", 86400), ("h", 3600), ("min", 60)):
        if s >= size:
            return f"{s / size:.1f} {unit}"
    return f"{s:.0f} s"


def check_memory(parts: Mapping[str, int], what: str) -> int:
    """``ValueError`` naming the largest part unless the sum fits :func:`memory_limit`.
    ``parts``: ``{"the flags or fields that drive it": bytes}``."""
    total = sum(parts.values())
    limit, why = _memory_limit()
    if total > limit:
        worst = max(parts, key=parts.__getitem__)
        raise ValueError(
            f"{what} needs about {fmt_bytes(total)} of memory ({fmt_bytes(parts[worst])} "
            f"from {worst}), above the limit of {fmt_bytes(limit)} ({why}); lower {worst}"
        )
    return total


def check_time(agent_steps: float, what: str, driver: str) -> float:
    """``ValueError`` when ``agent_steps`` of simulation cannot finish in a week even at
    :data:`AGENT_STEPS_PER_S`; returns that lower-bound time in seconds."""
    seconds = agent_steps / AGENT_STEPS_PER_S
    if seconds > MAX_SECONDS:
        raise ValueError(
            f"{what} is {agent_steps:.3g} agent-steps, at least {fmt_seconds(seconds)} at the "
            f"simulator's best {AGENT_STEPS_PER_S / 1e6:.1f} M agent-steps/s (limit: one "
            f"week); lower {driver}"
        )
    return seconds


def check_evaluation(
    config: ScenarioConfig,
    episodes: int,
    num_envs: int,
    policies: int = 1,
    what: str = "",
    dense: bool = True,
) -> None:
    """The bounds of an evaluation: ``policies`` allocators x ``episodes`` episodes in
    batches of ``num_envs`` (``ValueError`` naming the flag to lower); ``dense``: False
    when every allocator is decentralised (:func:`env_bytes`)."""
    what = what or "this evaluation"
    batch = min(num_envs, episodes)
    check_memory(
        {
            _driver(config, batch, "--num-envs"): env_bytes(batch, config, dense),
            "--episodes": RECORD_BYTES * episodes * policies,
        },
        what,
    )
    work = float(policies) * episodes * config.horizon * config.num_agents
    check_time(work, what, "--episodes, --agents or horizon")


def _driver(config: ScenarioConfig, num_envs: int, envs_flag: str) -> str:
    """The input that makes the env batch large: the flag a user would lower."""
    m, a = task_slots(config)
    n = config.num_agents
    terms = {
        "--rate or horizon": TASK_BYTES * m + AGENT_TASK_BYTES * n * a,
        "--agents": PAIR_BYTES * n * n + AGENT_BYTES * n,
    }
    name = max(terms, key=terms.__getitem__)
    return f"{envs_flag} or {name}" if num_envs > 1 else name
