"""The scenario features of ours in a ``SwarmEnv`` (docs/scenario.md, *Heterogeneous fleet*,
*Lossy radio*): each episode's agent types and speed classes, the radio, and what they
change in a step and in the observation. Every part is None when its feature is off, and
then ``SwarmEnv`` computes exactly what it computed without them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from stagrl.config import ScenarioConfig
from stagrl.env import neighbour_intent as intent
from stagrl.env.radio import Radio, in_range, reach_over
from stagrl.env.tasks import Episode, TaskTable


@dataclass
class Fleet:
    """``agent_type [E, N]`` long (capability types), ``agent_v_max`` / ``agent_a_max [E, N]``
    float32 m/s, m/s² (speed classes), ``radio`` (the lossy radio); None when off."""

    agent_type: torch.Tensor | None = None
    agent_v_max: torch.Tensor | None = None
    agent_a_max: torch.Tensor | None = None
    radio: Radio | None = None

    @classmethod
    def of(cls, cfg: ScenarioConfig, episodes: list[Episode], seeds: list[int], backend: str):
        fleet = cls()
        if cfg.num_task_types:
            fleet.agent_type = torch.from_numpy(np.stack([ep.agent_type for ep in episodes]))
        if cfg.speed_classes:
            v = np.stack([ep.agent_v_max for ep in episodes]).astype(np.float32)
            a = np.stack([ep.agent_a_max for ep in episodes]).astype(np.float32)
            fleet.agent_v_max, fleet.agent_a_max = torch.from_numpy(v), torch.from_numpy(a)
        if cfg.radio:
            fleet.radio = Radio(cfg.radio_loss, cfg.radio_latency, cfg.comm_radius, backend)
            fleet.radio.reset(seeds)
        return fleet

    @property
    def plain_claims(self) -> bool:
        """Whether the claims are the plain scenario's (no types, no radio)."""
        return self.agent_type is None and self.radio is None

    def limits(self, cfg: ScenarioConfig) -> tuple:
        """``(v_max, a_max)`` of the motion: the scenario's floats, or each agent's own."""
        if self.agent_v_max is None:
            return cfg.v_max, cfg.a_max
        return self.agent_v_max, self.agent_a_max

    def may_start(self, tasks: TaskTable, target: torch.Tensor, arrived: torch.Tensor):
        """``arrived [E, N]`` less the agents whose target task needs another type (they
        cannot start service, stage 4)."""
        if self.agent_type is None:
            return arrived
        return arrived & (tasks.type.gather(1, target.clamp_min(0)) == self.agent_type)

    def relay_heard(self, relay_hops: int) -> torch.Tensor | None:
        """``[E, N, N]`` who relays to whom over this step's delivered links (radio), else
        None (the relay's own comm graph)."""
        if self.radio is None or not relay_hops:
            return None
        return reach_over(self.radio.link, relay_hops)

    def observation(
        self, cfg: ScenarioConfig, tasks: TaskTable, lid: torch.Tensor, gid: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """The features' observation keys (only when the feature is on): ``agent_type``,
        ``task_type [E, N, K]`` and ``global_task_type [E, A]`` (capability types; -1 in
        padding) and ``agent_kin [E, N, 2]`` (speed classes)."""
        out = {}
        if self.agent_type is not None:
            out["agent_type"] = self.agent_type.clone()  # [E, N]
            out["task_type"] = torch.where(lid >= 0, slot_types(tasks, lid), -1)  # [E, N, K]
            types = tasks.type.gather(1, gid.clamp_min(0))  # [E, A]
            out["global_task_type"] = torch.where(gid >= 0, types, -1)
        if self.agent_v_max is not None:  # [E, N, 2]
            out["agent_kin"] = torch.stack(
                [self.agent_v_max / cfg.v_max, self.agent_a_max / cfg.a_max], -1
            )
        return out

    def claims(self, cfg, pos, target, tdist, lid, relayed, slot_dist, tasks, backend):
        """The claims ``[E, N, K, 3]`` with the features: over the radio's delivered intent
        messages (their stated positions and targets, ``radio_latency`` steps old) and,
        with capability types, only over the heard agents of each slot's type (with
        ``relay_claims``, relayed slots over ``relay_hops + 1`` hops of those links)."""
        sender = (pos, target, tdist)
        if self.radio is not None:
            sender, link = self.radio.intent()  # [E, N, N] receiver, sender
        else:
            link = in_range(pos, cfg.comm_radius)
        types = None if self.agent_type is None else (slot_types(tasks, lid), self.agent_type)
        who = (pos, target, tdist, lid, tasks.pos, slot_dist)
        opts = {"sender": sender, "types": types, "backend": backend}
        claim = intent.heard_claims(*who, link, cfg.obs_radius, **opts)
        if cfg.relay_claims and bool(relayed.any()):  # the relayers pass on who they hear
            reach = reach_over(link, cfg.relay_hops + 1)
            far = intent.heard_claims(*who, reach, cfg.obs_radius, **opts)
            claim = torch.where(relayed.unsqueeze(-1), far, claim)
        return claim


def slot_types(tasks: TaskTable, lid: torch.Tensor) -> torch.Tensor:
    """``[E, N, K]`` the type each slot's task requires (padding reads task 0's)."""
    e, n, k = lid.shape
    return tasks.type.gather(1, lid.clamp_min(0).reshape(e, n * k)).reshape(e, n, k)
