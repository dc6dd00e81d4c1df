"""Scenario presets by name, read from TOML (``stagrl/data/presets.toml``).

A preset file is a TOML document of tables, one per preset, whose keys are
:class:`ScenarioConfig` fields (unknown keys are errors; fields not given take their
defaults)::

    ["paper-n30-l0.6"]
    num_agents = 30
    arrival_rate = 0.6

The shipped presets are the paper's cells: ``paper-n30-l{0.4,0.6,0.8,1}`` (Table 2, the
primary scenario N = 30, lambda = 0.6 also being Table 4's) and ``paper-n{20,30,40,50,60}-l0.8``
(Table 3); ``scaled-n{100,300,1000,3000,10000}`` grow the primary scenario with the fleet
at the paper's density (docs/scenario.md, *Scaled scenarios*). :func:`scenario` turns a
preset name, a TOML file of one scenario, a dict or a :class:`ScenarioConfig` into a
:class:`ScenarioConfig`.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from stagrl.config import ScenarioConfig

PRESETS_FILE = Path(__file__).parent / "data" / "presets.toml"


def load_presets(path: str | Path | None = None) -> dict[str, ScenarioConfig]:
    """``{name: ScenarioConfig}`` of every preset in ``path`` (default: the shipped file)."""
    file = Path(path) if path is not None else PRESETS_FILE
    data = _read_toml(file)
    out = {}
    for name, table in data.items():
        if not isinstance(table, dict):
            raise ValueError(
                f"{file}: preset {name!r} must be a table of ScenarioConfig fields, "
                f"got {type(table).__name__}"
            )
        try:
            out[name] = ScenarioConfig.from_dict(table)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{file}: preset {name!r}: {err}") from None
    return out


def preset_names(path: str | Path | None = None) -> list[str]:
    return list(load_presets(path))


def preset(name: str, path: str | Path | None = None) -> ScenarioConfig:
    """The preset ``name`` of ``path`` (default: the shipped presets)."""
    presets = load_presets(path)
    if name not in presets:
        raise ValueError(f"unknown scenario preset {name!r}; known: {', '.join(presets)}")
    return presets[name]


def scenario(spec: str | Path | dict[str, Any] | ScenarioConfig | None) -> ScenarioConfig:
    """A :class:`ScenarioConfig` from a preset name (``"paper-n30-l0.6"``), the path of a TOML
    file whose top-level keys are ScenarioConfig fields, a dict of fields, a
    :class:`ScenarioConfig` (returned as is) or ``None`` (the defaults)."""
    if spec is None:
        return ScenarioConfig()
    if isinstance(spec, ScenarioConfig):
        return spec
    if isinstance(spec, dict):
        return ScenarioConfig.from_dict(spec)
    if isinstance(spec, Path) or (isinstance(spec, str) and spec.endswith(".toml")):
        file = Path(spec)
        try:
            return ScenarioConfig.from_dict(_read_toml(file))
        except (TypeError, ValueError) as err:
            raise ValueError(f"{file}: {err}") from None
    if isinstance(spec, str):
        return preset(spec)
    raise ValueError(
        "scenario must be a preset name, a .toml path, a dict or a ScenarioConfig, "
        f"got {type(spec).__name__}"
    )


def _read_toml(file: Path) -> dict[str, Any]:
    try:
        with open(file, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ValueError(f"scenario file {file} does not exist") from None
    except IsADirectoryError:
        raise ValueError(f"scenario file {file} is a folder, not a TOML file") from None
    except OSError as err:
        raise ValueError(f"cannot read scenario file {file}: {err.strerror or err}") from None
    except UnicodeDecodeError:
        raise ValueError(f"{file} is not valid TOML: not UTF-8 text") from None
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{file} is not valid TOML: {err}") from None
