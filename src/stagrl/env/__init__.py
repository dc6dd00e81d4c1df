"""The swarm simulator."""

from stagrl.env.swarm_env import KEEP, RELEASE, SwarmEnv

__all__ = ["KEEP", "RELEASE", "SwarmEnv"]
