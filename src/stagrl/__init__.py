"""stagrl: STA-GRL and baselines for multi-agent dynamic task allocation."""

from stagrl.config import ScenarioConfig
from stagrl.env import SwarmEnv
from stagrl.make import make_env

__version__ = "0.1.0"

__all__ = ["ScenarioConfig", "SwarmEnv", "__version__", "make_env"]
