"""``stagrl.make_env``: one entry point to the simulator in each library's convention.

======================  =================================================  ==============
backend                 returns                                            batch
======================  =================================================  ==============
``"native"``            :class:`stagrl.env.SwarmEnv` (dict of tensors)     ``num_envs``
``"torchrl"``           :class:`stagrl.env.torchrl.SwarmTorchRLEnv`        ``[num_envs]``
                        (``pip install 'stagrl[torchrl]'``)
``"pettingzoo"``        :class:`stagrl.env.pettingzoo.SwarmParallelEnv`    one env only
======================  =================================================  ==============
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from stagrl.config import ScenarioConfig
from stagrl.presets import scenario
from stagrl.utils import is_int

BACKENDS = ("native", "torchrl", "pettingzoo")


def make_env(
    name_or_config: str | Path | dict[str, Any] | ScenarioConfig | None = "paper-n30-l0.6",
    num_envs: int = 1,
    backend: str = "native",
    seed: int = 0,
    **kwargs: Any,
):
    """The scenario ``name_or_config`` as an env of ``backend``.

    ``name_or_config``: a preset name (``"paper-n30-l0.6"``, the Table 2 / 3 cells, see
    :mod:`stagrl.presets`), the path of a TOML file of ScenarioConfig fields, a dict of
    fields or a :class:`ScenarioConfig`. ``num_envs``: the batch size E (``"pettingzoo"``:
    must be 1). ``seed``: env e of the first reset plays episode seed ``seed + e``.
    ``kwargs`` go to the backend's constructor (``max_obs_tasks``, ``max_global_tasks``
    for torchrl; ``max_obs_tasks``, ``observation``, ``render_mode`` for pettingzoo;
    ``record_events`` and ``kernels`` (SwarmEnv's ``backend``: auto / numba / torch) for
    native).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if not is_int(num_envs) or num_envs <= 0:
        raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
    if not is_int(seed):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    cfg = scenario(name_or_config)
    if backend == "native":
        from stagrl.env import SwarmEnv

        kernels = kwargs.pop("kernels", "auto")
        return SwarmEnv(cfg, num_envs=num_envs, seed=seed, backend=kernels, **kwargs)
    if backend == "torchrl":
        try:
            from stagrl.env.torchrl import SwarmTorchRLEnv
        except ImportError as err:
            raise ValueError(
                f"backend 'torchrl' needs torchrl ({err}): pip install 'stagrl[torchrl]'"
            ) from None
        return SwarmTorchRLEnv(cfg, num_envs=num_envs, seed=seed, **kwargs)
    if num_envs != 1:
        raise ValueError(
            f"backend 'pettingzoo' is one env (PettingZoo has no batch), got num_envs={num_envs}"
        )
    from stagrl.env.pettingzoo import parallel_env

    return parallel_env(cfg, seed=seed, **kwargs)
