"""SwarmEnv: the batched UAV-swarm dynamic task allocation simulator (paper sections 2, 4.1).

Batch-first torch tensors; E envs, N agents, K observed-task slots, A global task slots.

Observation (dict returned by ``reset``/``step``):

============================  ===============  ==============================================
key                           shape            meaning
============================  ===============  ==============================================
``agent``                     [E, N, 6]  f32   s_i^a = [x, y, vx, vy, psi, e] normalised
``tasks``                     [E, N, K, 5] f32 eq. 11 node features of observed tasks
``edges``                     [E, N, K, 3] f32 eq. 12 edge features [unit(p_i-p_k), d/R_obs]
``claims``                    [E, N, K, 3] f32 neighbour intent [claimed, lead, nearer_free] (ours)
``task_mask``                 [E, N, K] bool   slot holds an observed (or relayed) task
``relayed``                   [E, N, K] bool   task heard from a neighbour, not seen (ours;
                                               all False unless ``relay_hops``)
``task_id``                   [E, N, K] long   episode-unique task id (-1 in padding)
``action_mask``               [E, N, K+1] bool index 0 (idle) always valid
``free``                      [E, N] bool      agent may choose this step (no committed task)
``target``                    [E, N] long      current target task id (-1 none)
``in_service``                [E, N] bool      agent is serving its target
``time_left``                 [E, N] f32       time to the horizon / time scale (ours: the
                                               clock every agent keeps)
``global_tasks``              [E, A, 6] f32    all arrived open tasks: eq. 11 + [in_service]
``global_task_mask``          [E, A] bool
``global_task_id``            [E, A] long      (-1 in padding)
``global_target``             [E, N] long      column of ``global_tasks`` targeted (-1 none)
``service_left``              [E, N] f32       service time left / time scale (0 unless in
                                               service; read by critics, ours)
``time``                      [E] f32          simulation time t (s)
``service_intent``            [E, N, K, 2] f32 only with ``ScenarioConfig.service_intent``:
                                               heard busy agents' next tasks (ours)
``agent_type``                [E, N] long      only with ``num_task_types``: capability type
``task_type``                 [E, N, K] long   type a slot's task requires (-1 in padding)
``global_task_type``          [E, A] long      type a column's task requires (-1 in padding)
``agent_kin``                 [E, N, 2] f32    only with ``speed_classes``: own [v_max,
                                               a_max] / the scenario's (ours)
============================  ===============  ==============================================

The table is ``stagrl.env.observation.OBS_SPEC`` (which buffers, models and checkpoints
read; a test holds the env and this table to it). Observed tasks (eq. 2) are the arrived
tasks that nobody serves with ``|p_i - p_k| <= R_obs``, nearest first. With
``ScenarioConfig.relay_hops = h > 0`` (ours, docs/scenario.md, *Relayed information*) the
slots after them hold the tasks that agents within h hops of ``comm_radius`` observe and
agent i does not (nearest first, ``relayed`` True, edge ``d/R_obs > 1``); they are real
slots (claims, action mask: an agent may commit to one). K is the largest count in the
batch (or ``max_obs_tasks`` if set; what the cap drops is counted in
``info["dropped_obs_tasks"]``).

Actions (eq. 3, :meth:`SwarmEnv.step`): ``LongTensor [E, N]``; a free agent's ``0`` = idle
(fly home: the patrol behaviour), ``k >= 1`` = commit to slot k-1 of its last observation.
A committed agent keeps its task until it completes it or the task disappears; its action
is ignored. Centralised allocators use :meth:`SwarmEnv.step_global` instead.

Order of operations in one step from time t to t + dt (docs/scenario.md):
arrivals (tasks with arrival <= t are in the observation the actions refer to) ->
decisions -> motion -> arrival / service start -> service progress / completion ->
expiry -> metrics (and the observation at t + dt).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from stagrl.config import PAID_AT_COMPLETION, SHARED_FLIGHT, ScenarioConfig
from stagrl.env import observation as ob
from stagrl.env import reward as rw
from stagrl.env import tasks as lifecycle
from stagrl.env.actions import (  # KEEP, RELEASE re-exported
    KEEP,  # noqa: F401
    RELEASE,  # noqa: F401
    check_actions,
    check_point,
    global_targets,
    local_targets,
    waypoint_agents,
)
from stagrl.env.dynamics import integrate
from stagrl.env.events import step_events
from stagrl.env.fleet import Fleet
from stagrl.env.metrics import MetricAccumulator
from stagrl.env.tasks import ACTIVE, COMPLETED, IN_SERVICE, TaskTable, sample_episode


class SwarmEnv:
    """Batched simulator. Episode ``e`` of a batch reset with seed ``s`` is a pure function of
    ``s + e`` (same whatever ``num_envs`` and slot). Each later ``reset()`` without a seed
    moves on to the next ``num_envs`` seeds."""

    def __init__(
        self,
        config: ScenarioConfig | None = None,
        num_envs: int = 1,
        seed: int = 0,
        record_events: bool = False,
        backend: str = "auto",
    ) -> None:
        if not isinstance(num_envs, int) or num_envs <= 0:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        self.cfg = config if config is not None else ScenarioConfig()
        if not isinstance(self.cfg, ScenarioConfig):
            raise ValueError(f"config must be a ScenarioConfig, got {type(config).__name__}")
        self.num_envs = num_envs
        self.num_agents = self.cfg.num_agents
        self._next_seed = int(seed)
        self.record_events = record_events
        if backend not in ("auto", "numba", "torch"):
            raise ValueError(f"backend must be 'auto', 'numba' or 'torch', got {backend!r}")
        # hot loops (motion, local star graphs, compaction): compiled kernels or the torch
        # reference; "auto" = numba when installed
        self.backend = backend
        self.events: list[dict] = []
        self.time_scale = max(self.cfg.deadline_max, self.cfg.service_max)
        self.seeds: list[int] = []
        self._obs: dict[str, torch.Tensor] | None = None

    # ------------------------------------------------------------------ reset
    def reset(
        self, seed: int | None = None, seeds: list[int] | None = None
    ) -> dict[str, torch.Tensor]:
        """Start E new episodes: seeds ``seed + e`` (or the explicit list ``seeds``)."""
        if seeds is None:
            base = self._next_seed if seed is None else int(seed)
            seeds = [base + e for e in range(self.num_envs)]
        elif len(seeds) != self.num_envs:
            raise ValueError(f"expected {self.num_envs} seeds, got {len(seeds)}")
        self.seeds = [int(s) for s in seeds]
        self._next_seed = self.seeds[-1] + 1
        cfg, e, n = self.cfg, self.num_envs, self.num_agents
        episodes = [sample_episode(cfg, s) for s in self.seeds]
        self.tasks = TaskTable.from_episodes(episodes)
        m = self.tasks.arrival.shape[1]
        self.num_task_slots = m  # real tasks + one padding sink column
        self.home = torch.from_numpy(np.stack([ep.home for ep in episodes]).astype(np.float32))
        self.pos = self.home.clone()  # [E, N, 2]
        self.vel = torch.zeros(e, n, 2)  # [E, N, 2]
        self.heading = torch.zeros(e, n)  # [E, N]
        self.energy = torch.full((e, n), float(cfg.energy_capacity))  # [E, N]
        self.target = torch.full((e, n), -1, dtype=torch.long)  # [E, N] task id
        self.in_service = torch.zeros(e, n, dtype=torch.bool)  # [E, N]
        self.status = torch.full((e, m), ACTIVE, dtype=torch.int8)  # [E, M]
        self.start_time = torch.full((e, m), math.nan)  # [E, M]
        self.end_time = torch.full((e, m), math.nan)  # [E, M] completion or expiry
        self.server = torch.full((e, m), -1, dtype=torch.long)  # [E, M]
        # the scenario features (ours, docs/scenario.md): types, speed classes, the radio
        self.fleet = Fleet.of(cfg, episodes, self.seeds, self.backend)
        self._ones = torch.ones(e)
        self.t = 0.0
        self.steps = 0
        self.metrics = MetricAccumulator(e)
        self.events = []
        self._obs = self._observe()
        return self._obs

    # ------------------------------------------------------------------ actions
    def step(self, actions: torch.Tensor, waypoint: torch.Tensor | None = None):
        """Advance one step with local actions (eq. 3). Returns ``(obs, reward [E, N],
        done [E], info)``. ``waypoint [E, N, 2]`` (optional, ours: idle positioning,
        docs/scenario.md *Waypoints*): a point in metres where an agent left idle by this
        step flies instead of home; NaN = home."""
        obs = self._require_obs()
        actions = self._check_actions(actions)
        # self._slots [E, N] = obs["task_mask"].sum(-1)
        new_target = local_targets(actions, obs, self._slots, self.target)
        if waypoint is None:
            return self._advance(new_target)
        return self._advance(new_target, point=self._check_point(waypoint))

    def step_global(self, assignment: torch.Tensor, waypoint: torch.Tensor | None = None):
        """Advance one step with a centralised assignment ``[E, N]``: ``j >= 0`` sends the
        agent to column j of ``obs["global_tasks"]`` (re-targeting a travelling agent is
        allowed), ``RELEASE (-1)`` makes it idle, ``KEEP (-2)`` leaves it as it is. Agents in
        service are never changed. ``waypoint [E, N]`` (optional): a task id ``k >= 0`` of
        the episode (arrived or not) makes a released agent idle flying to that task's
        position instead of home (the waypoint of offline planners, e.g. clairvoyant); -1
        = home. A float ``waypoint [E, N, 2]`` instead gives points in metres, as in
        :meth:`step`: every agent left idle flies there (NaN = home)."""
        obs = self._require_obs()
        assignment = self._check_actions(assignment)
        new_target = global_targets(assignment, obs, self.in_service, self.target)
        if waypoint is None:
            return self._advance(new_target)
        if torch.is_tensor(waypoint) and waypoint.dtype.is_floating_point:
            return self._advance(new_target, point=self._check_point(waypoint))
        waypoint = self._check_actions(waypoint)
        toward = waypoint_agents(waypoint, assignment, self.in_service, self.tasks.count)
        if not bool(toward.any()):
            return self._advance(new_target)
        return self._advance(new_target, torch.where(toward, waypoint, -1))

    def _require_obs(self) -> dict[str, torch.Tensor]:
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        if self.steps >= self.cfg.horizon:
            raise RuntimeError("episode is over (done); call reset()")
        return self._obs

    def _check_actions(self, actions) -> torch.Tensor:
        return check_actions(actions, self.num_envs, self.num_agents)

    def _check_point(self, point) -> torch.Tensor:
        return check_point(point, self.num_envs, self.num_agents, self.cfg.world_size)

    # ------------------------------------------------------------------ dynamics
    def _advance(
        self,
        target: torch.Tensor,
        waypoint: torch.Tensor | None = None,
        point: torch.Tensor | None = None,
    ):
        """One step t -> t + dt, stage by stage as docs/scenario.md orders them (stage 1,
        the arrivals, happened when the observation the actions refer to was built).
        ``waypoint``: task ids idle agents fly to; ``point [E, N, 2]``: positions (NaN:
        home)."""
        cfg = self.cfg
        t_new = self.t + cfg.dt
        grounded = None
        if cfg.ground_when_empty:
            grounded = self.energy <= 0
            target = torch.where(grounded & ~self.in_service, -1, target)
        self.target = target

        # -- 3. motion (eq. 4-5) toward the target task, or home when idle
        flown, arrived = self._move(target, waypoint, point, grounded)  # [E, N] m, [E, N]

        arrived = self.fleet.may_start(self.tasks, target, arrived)  # ours: the task's type

        # -- 2, 4-7: conflicts (on the targets that drove this motion), service starts,
        # completions (eq. 8), expiry (eq. 6), freed targets; the task table in place
        st = self._serve(target, arrived, t_new)
        done_srv, t_arrival = st.done, st.t_arrival
        latency = torch.where(done_srv, t_new - t_arrival, 0.0).sum(1)
        response = torch.where(done_srv, st.t_start - t_arrival, 0.0).sum(1)  # ART

        # -- the step's reward (eq. 7-10, or our presets; stagrl.env.reward)
        reward = self._reward(st, flown)  # [E, N]

        self.metrics.add("completed", st.completed)
        self.metrics.add("expired", st.num_expired)
        self.metrics.add("response", response)
        self.metrics.add("latency", latency)
        self.metrics.add("return", reward.sum(1))
        if self.record_events:
            self.events += step_events(
                self.tasks, st.starts, done_srv, st.expired, self.t, t_new, target, st.travelling
            )
        self.t = t_new
        self.steps += 1
        self._obs = self._observe()
        info: dict = {"dropped_obs_tasks": self._dropped}
        done = torch.full((self.num_envs,), self.steps >= cfg.horizon)
        if self.steps >= cfg.horizon:
            info["episode"] = self.episode_metrics()
        return self._obs, reward, done, info

    def _move(self, target, waypoint, point, grounded):
        """Motion (eq. 4-5): every agent flies toward its target task, or when idle to its
        waypoint task, its idle point or home (a grounded agent stays put). Updates
        position, velocity, heading and energy; returns ``(flown [E, N] m, arrived [E,
        N])``."""
        cfg = self.cfg
        has = target >= 0
        home = self.home  # [E, N, 2] where idle agents fly
        if waypoint is not None:  # step_global's waypoints (task ids, -1 none)
            wpos = self.task_positions(waypoint)  # [E, N, 2]
            home = torch.where((waypoint >= 0).unsqueeze(-1), wpos, home)
        if point is not None:  # idle positioning (ours): points in metres, NaN = home
            home = torch.where(torch.isnan(point), home, point)
        tpos = self.task_positions(target)  # [E, N, 2]
        goal = torch.where(has.unsqueeze(-1), tpos, home)  # [E, N, 2]
        if cfg.ground_when_empty:
            goal = torch.where(grounded.unsqueeze(-1), self.pos, goal)
        old_pos = self.pos
        v_max, a_max = self.fleet.limits(cfg)  # speed classes (ours): each agent's own
        self.pos, self.vel, arrived = integrate(
            self.pos,
            self.vel,
            goal,
            v_max,
            a_max,
            cfg.dt,
            cfg.arrival_radius,
            cfg.world_size,
            self.backend,
        )
        flown = torch.linalg.vector_norm(self.pos - old_pos, dim=-1)  # [E, N]
        moving = torch.linalg.vector_norm(self.vel, dim=-1) > 1e-6
        self.heading = torch.where(
            moving, torch.atan2(self.vel[..., 1], self.vel[..., 0]), self.heading
        )
        self.energy = (self.energy - cfg.energy_per_metre * flown).clamp_min(0.0)
        return flown, arrived

    def _serve(self, target, arrived, t_new):
        """Stages 2, 4-7 (``tasks.advance_tasks``): updates the task table, ``in_service``
        and ``target`` in place and counts the step's targeting and conflicts; returns the
        step's task events."""
        self.in_service, self.target, st = lifecycle.advance_tasks(
            target,
            self.in_service,
            arrived,
            self.status,
            self.start_time,
            self.end_time,
            self.server,
            self.tasks,
            self.t,
            t_new,
            self.backend,
        )
        self.metrics.add("targeting", st.targeting)
        self.metrics.add("shared", st.num_shared)
        self.metrics.add("conflict_steps", st.num_shared > 0)
        self.metrics.add("steps", self._ones)
        return st

    def _reward(self, st, flown: torch.Tensor) -> torch.Tensor:
        """The step's reward ``[E, N]`` (eq. 7-10, or our presets; ``stagrl.env.reward``)
        from its task events ``st`` and the distances flown ``flown [E, N]`` (m)."""
        cfg = self.cfg
        n_exp = st.num_expired  # [E]
        any_exp = bool(n_exp.any())
        r_exp = None
        if cfg.reward == "paper":
            margin = (st.t_deadline - st.t_start) / st.t_service  # tau_rem at start / tau_req
            r_comp = rw.r_comp(st.done, margin)  # eq. 8
            if any_exp:  # eq. 10: agents within R_obs of an expiring task
                r_exp = rw.r_exp_tasks(
                    self.pos, self.tasks.pos, st.expired, cfg.obs_radius, self.backend
                )
        else:  # tcr / team / coop pay the start, team-done / coop-done the completion;
            # expiries shared; coop / coop-done share the distance term too
            if cfg.reward == "tcr":
                r_comp = rw.r_start(st.starts)
            else:
                r_comp = rw.r_team(st.done if cfg.reward in PAID_AT_COMPLETION else st.starts)
            if any_exp:
                r_exp = rw.r_exp_team(n_exp, self.num_agents)
        r_dist = rw.r_dist_team(flown) if cfg.reward in SHARED_FLIGHT else rw.r_dist(flown)
        return rw.combine(r_dist, r_comp, r_exp, cfg)  # eq. 7, [E, N]

    def episode_metrics(self) -> dict[str, torch.Tensor]:
        """Per-env metrics of the current episodes so far (``[E]`` float64 each)."""
        arrived_mask = self.tasks.arrival <= self.t
        open_tasks = (arrived_mask & ((self.status == ACTIVE) | (self.status == IN_SERVICE))).sum(1)
        # deadline passed: every such task is resolved (started in time, or expired)
        due = arrived_mask & (self.tasks.deadline < self.t)
        started = (self.status == IN_SERVICE) | (self.status == COMPLETED)
        return self.metrics.episode(
            open_tasks, arrived_mask.sum(1), due.sum(1), (due & started).sum(1)
        )

    # ------------------------------------------------------------------ observation
    def _observe(self) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        e, n = self.num_envs, self.num_agents
        # global list: every arrived task that is open (unstarted or in service)
        gl = ob.global_list(
            self.status,
            self.tasks.arrival,
            self.tasks.deadline,
            self.tasks.service,
            self.tasks.pos,
            self.target,
            self.t,
            cfg.world_size,
            self.time_scale,
            IN_SERVICE,
            self.backend,
        )
        gvalid, gfeat, gid_p = gl["gvalid"], gl["gfeat"], gl["gid"]
        width = gvalid.shape[1]

        # the comm graph's neighbour lists, shared by the relay and the claims (numba; without
        # relay the claims need only the free agents and find them themselves)
        graph = ob.comm_graph(self.pos, cfg.comm_radius, self.backend) if cfg.relay_hops else None
        tpos = self.task_positions(self.target)  # [E, N, 2]
        tdist = torch.linalg.vector_norm(self.pos - tpos, dim=-1)  # [E, N]
        if self.fleet.radio is not None:  # ours: this step's messages
            self.fleet.radio.push(self.steps, self.pos, self.target, tdist)
        lfeat, edges, mask, lid, relayed = self._star_graphs(gl, graph)
        if self.fleet.plain_claims:
            claim = self._claims(lid, relayed, edges, graph, tdist)
        else:  # ours: over the radio's messages, of the slots' types
            claim = self.fleet.claims(
                cfg, self.pos, self.target, tdist, lid, relayed, edges[..., 2] * cfg.obs_radius,
                self.tasks, self.backend,
            )  # fmt: skip

        free = self.target < 0
        if cfg.ground_when_empty:
            free &= self.energy > 0
        extra = {}
        tslot = self.target.clamp_min(0)
        ends = self.start_time.gather(1, tslot) + self.tasks.service.gather(1, tslot)  # [E, N]
        left = torch.where(self.in_service, (ends - self.t).clamp_min(0.0), 0.0)  # [E, N] s
        if cfg.service_intent:  # optional (ours): what heard agents in service do next
            extra["service_intent"] = self._service_intent(left, lid, edges, lfeat)
        return {
            "agent": ob.agent_features(
                self.pos,
                self.vel,
                self.heading,
                self.energy,
                cfg.world_size,
                cfg.v_max,
                cfg.energy_capacity,
            ),
            "tasks": lfeat,
            "edges": edges,
            "claims": claim,
            "task_mask": mask,
            "relayed": relayed,
            "task_id": lid,
            "action_mask": torch.cat([torch.ones(e, n, 1, dtype=torch.bool), mask], -1),
            "free": free,
            "target": self.target.clone(),
            "in_service": self.in_service.clone(),
            "time_left": torch.full((e, n), (cfg.horizon * cfg.dt - self.t) / self.time_scale),
            "global_tasks": gfeat[:, :width],
            "global_task_mask": gvalid,
            "global_task_id": gid_p[:, :width],
            "global_target": gl["gtarget"],  # where each agent's target sits in the list
            "service_left": left / self.time_scale,
            "time": torch.full((e,), self.t),
            **extra,
            **self.fleet.observation(cfg, self.tasks, lid, gid_p[:, :width]),
        }

    def _service_intent(self, left, lid, edges, lfeat) -> torch.Tensor:
        """``obs["service_intent"]`` (ours): per slot, what heard agents in service do next."""
        cfg = self.cfg
        return ob.service_intent(
            self.pos, self.in_service, left, lid, edges[..., 2] * cfg.obs_radius,
            lfeat[..., 3] * self.time_scale, cfg.comm_radius, cfg.v_max, cfg.a_max,
            self.time_scale, self.num_task_slots, self.backend,
        )  # fmt: skip

    def _star_graphs(self, gl: dict[str, torch.Tensor], graph: tuple | None):
        """Local star graphs (eq. 2): open tasks nobody serves within R_obs, nearest first;
        (ours) with relay_hops, then the tasks heard from neighbours, flagged relayed.
        Counts the slots (the valid actions) and what the cap drops; returns ``(tasks,
        edges, mask, task_id, relayed)``."""
        cfg = self.cfg
        heard = self.fleet.relay_heard(cfg.relay_hops)  # ours: relay over delivered links
        lfeat, edges, mask, lid, relayed, counts = ob.local_graphs(
            self.pos,
            gl["upos"],
            gl["uvalid"],
            gl["ucol"],
            gl["gfeat"],
            gl["gpos"],
            gl["gid"],
            cfg.obs_radius,
            cfg.max_obs_tasks,
            self.backend,
            cfg.comm_radius,
            cfg.relay_hops,
            graph,
            heard,
        )
        k = mask.shape[-1]
        self._slots = counts.clamp_max(k)  # [E, N] observed slots, the valid actions 1..
        self._dropped = (counts - k).clamp_min(0).sum(1)  # [E]
        self.metrics.add("dropped", self._dropped)
        return lfeat, edges, mask, lid, relayed

    def _claims(self, lid, relayed, edges, graph, tdist) -> torch.Tensor:
        """Neighbour intent (ours) ``[E, N, K, 3]``: who of the agents i hears flies to each
        of its tasks (with relay_claims, over the relay's reach for relayed slots).
        ``tdist [E, N]``: each agent's distance to its target (m)."""
        cfg = self.cfg
        who = (self.pos, self.target, tdist, lid, self.tasks.pos, edges[..., 2] * cfg.obs_radius)
        radii = (cfg.comm_radius, cfg.obs_radius)
        claim = ob.claims(*who, *radii, self.num_task_slots, self.backend, graph)
        if cfg.relay_claims:  # ours: the relayers pass on who they hear flying to a task
            claim = ob.relayed_claims(
                claim, relayed, *who, *radii, cfg.relay_hops, self.num_task_slots, self.backend,
                graph,
            )  # fmt: skip
        return claim

    # ------------------------------------------------------------------ raw state
    def task_positions(self, task_id: torch.Tensor) -> torch.Tensor:
        """World positions (m) of task ids ``[E, ...]`` (padding ids give (0, 0))."""
        e = task_id.shape[0]
        flat = task_id.reshape(e, -1).clamp_min(0)
        out = self.tasks.pos.gather(1, flat.unsqueeze(-1).expand(-1, -1, 2))
        return out.reshape(*task_id.shape, 2)
