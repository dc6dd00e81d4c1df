"""RGB frames of a :class:`SwarmEnv` and GIF export of one episode.

Drawn per frame (world coordinates in metres, ``[0, L]^2``):

- agents as triangles filled by state: grey idle (free, flying home), black travelling
  to a target, a larger blue one serving (inside its task's hollow blue square); a
  heading arrow in the agent's colour while it flies (none while it serves and hovers);
  a faint circle of radius R_obs around each;
- open tasks (arrived, nobody serving) as discs coloured by time to deadline
  tau_rem in ``[0, deadline_max]`` s (red = urgent; colour bar on the right);
- in-service tasks as hollow blue squares;
- a line from every agent to its current target task;
- a title with the time, and completed / expired / open task counts.

Matplotlib is used through its object API with an Agg canvas created here, so importing
or using this module never changes the process-wide backend (``pyplot`` is not touched).
One :class:`FrameRenderer` keeps one figure: the static parts (axes, colour bar, legend)
are drawn once and each frame only redraws the moving artists on a saved background.
"""

from __future__ import annotations

import math
import os
import tempfile
from typing import Protocol

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import EllipseCollection, LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from PIL import Image

from stagrl.config import ScenarioConfig
from stagrl.env.swarm_env import SwarmEnv
from stagrl.env.tasks import ACTIVE, IN_SERVICE


class Allocator(Protocol):
    """What rendering needs of an allocator (``stagrl.policies.Policy`` has it): the
    scenario its env is built with, a per-episode reset, ``act`` and which env entry point
    its actions are for (``mode``: ``"local"`` for ``step``, ``"global"`` for
    ``step_global``)."""

    mode: str

    def env_config(self, config: ScenarioConfig) -> ScenarioConfig: ...
    def reset(self, num_envs: int, seeds: list[int] | None = None) -> None: ...
    def act(self, obs: dict[str, torch.Tensor]) -> torch.Tensor: ...


AGENT_COLOURS = np.array(
    [
        [0.55, 0.55, 0.55, 1.0],  # idle
        [0.05, 0.05, 0.05, 1.0],  # travelling
        [0.12, 0.35, 0.85, 1.0],  # serving
    ]
)
SERVED_FACE = (1.0, 1.0, 1.0, 0.0)  # hollow: the serving UAV inside stays visible
AGENT_SIZES = np.array([30.0, 30.0, 70.0])  # idle, travelling, serving (points^2)
URGENCY_CMAP = "RdYlGn"  # low tau_rem (urgent) red, high green
EMPTY = np.zeros((0, 2))
COLOURS = 255  # GIF palette size; one index stays free for "unchanged pixel" transparency


def _legend_handles() -> list[Line2D]:
    """The legend's entries: UAV states, heading, tasks, links and the sensing disc."""
    return [
        Line2D([], [], ls="", marker="^", color=AGENT_COLOURS[0], label="UAV idle"),
        Line2D([], [], ls="", marker="^", color=AGENT_COLOURS[1], label="UAV to target"),
        Line2D(
            [],
            [],
            ls="",
            marker="^",
            ms=8,
            mec="white",
            color=AGENT_COLOURS[2],
            label="UAV serving",
        ),
        Line2D(
            [],
            [],
            ls="-",
            lw=1.2,
            marker=">",
            ms=4,
            markevery=[-1],
            color=AGENT_COLOURS[1],
            label="heading (flying UAV)",
        ),
        Line2D(
            [],
            [],
            ls="",
            marker="o",
            ms=5,
            mfc=(0.95, 0.55, 0.2),
            mec="k",
            mew=0.3,
            label="open task",
        ),
        Line2D(
            [],
            [],
            ls="",
            marker="s",
            mfc=SERVED_FACE,
            mec=AGENT_COLOURS[2],
            label="task in service",
        ),
        Line2D([], [], color=(0.1, 0.1, 0.1, 0.45), label="UAV -> target"),
        Line2D(
            [],
            [],
            ls="",
            marker="o",
            ms=11,
            mfc=(0.25, 0.45, 0.9, 0.04),
            mec=(0.25, 0.45, 0.9, 0.5),
            label="sensing $R_{obs}$",
        ),
    ]


class FrameRenderer:
    """One reusable figure for frames of envs built from ``config``.

    ``draw(env, index)`` returns ``[H, W, 3]`` uint8; H and W are fixed by ``size`` (inches)
    and ``dpi``. Call :meth:`close` (or use as a context manager) to free the figure.
    """

    def __init__(
        self, config: ScenarioConfig, size: tuple[float, float] = (6.4, 5.2), dpi: int = 80
    ) -> None:
        self.cfg = config
        side = config.world_size
        self.fig = Figure(figsize=size, dpi=dpi)
        self.canvas = FigureCanvasAgg(self.fig)
        ax = self.ax = self.fig.add_axes((0.08, 0.09, 0.66, 0.84))
        ax.set_xlim(0.0, side)
        ax.set_ylim(0.0, side)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)", fontsize=8)
        ax.set_ylabel("y (m)", fontsize=8)
        ax.tick_params(labelsize=7)
        self._add_moving_artists()
        self._add_key()

        self._moving = (
            self.sensing,
            self.links,
            self.open_tasks,
            self.served_tasks,
            self.agents,
            self.headings,
            self.title,
        )
        for artist in self._moving:
            artist.set_animated(True)
        self.canvas.draw()  # static parts only (moving artists are animated)
        self._background = self.canvas.copy_from_bbox(self.fig.bbox)

    def _add_moving_artists(self) -> None:
        """The artists every frame redraws: sensing discs, links, tasks, UAVs, headings."""
        config, ax = self.cfg, self.ax
        side = config.world_size
        self.sensing = EllipseCollection(
            2 * config.obs_radius,
            2 * config.obs_radius,
            0.0,
            units="xy",
            offsets=EMPTY,
            offset_transform=ax.transData,
            facecolors=(0.25, 0.45, 0.9, 0.04),
            edgecolors=(0.25, 0.45, 0.9, 0.22),
            linewidths=0.6,
        )
        ax.add_collection(self.sensing)
        self.links = LineCollection([], colors=(0.1, 0.1, 0.1, 0.45), linewidths=0.8)
        ax.add_collection(self.links)
        self.open_tasks = ax.scatter(
            EMPTY[:, 0],
            EMPTY[:, 1],
            c=np.zeros(0),
            cmap=URGENCY_CMAP,
            vmin=0.0,
            vmax=config.deadline_max,
            s=28,
            marker="o",
            edgecolors="k",
            linewidths=0.3,
            zorder=3,
        )
        self.served_tasks = ax.scatter(
            EMPTY[:, 0],
            EMPTY[:, 1],
            s=150,
            marker="s",
            facecolors=SERVED_FACE,
            edgecolors=AGENT_COLOURS[2],
            linewidths=1.3,
            zorder=3,
        )
        self.agents = ax.scatter(
            EMPTY[:, 0], EMPTY[:, 1], s=36, marker="^", edgecolors="white", linewidths=0.4, zorder=4
        )
        self.arrow = 0.035 * side  # heading arrow length (m)
        zeros = np.zeros(config.num_agents)
        self.headings = ax.quiver(
            zeros,
            zeros,
            zeros,
            zeros,
            angles="xy",
            scale_units="xy",
            scale=1.0,
            width=0.003,
            color="k",
            zorder=3.5,  # under the triangles: an arrow never hides a UAV's state
        )
        self.title = ax.set_title("", fontsize=9)

    def _add_key(self) -> None:
        """The colour bar of open tasks' urgency and the legend, right of the map."""
        cax = self.fig.add_axes((0.79, 0.42, 0.025, 0.51))
        bar = self.fig.colorbar(self.open_tasks, cax=cax)
        bar.set_label("open task: $\\tau_{rem}$ (s)", fontsize=8)
        bar.ax.tick_params(labelsize=7)
        handles = _legend_handles()
        self.fig.legend(
            handles=handles,
            loc="lower left",
            bbox_to_anchor=(0.755, 0.08),
            fontsize=7,
            frameon=False,
            handletextpad=0.3,
            borderaxespad=0.0,
        )

    def draw(self, env: SwarmEnv, index: int = 0) -> np.ndarray:
        """``[H, W, 3]`` uint8 RGB frame of env slot ``index`` at its current time."""
        _check_env(env, index)
        if env.cfg != self.cfg:
            raise ValueError("env.cfg differs from the config this FrameRenderer was built for")
        cfg, tk = env.cfg, env.tasks
        pos = env.pos[index].numpy().astype(np.float64)  # [N, 2]
        heading = env.heading[index].numpy()  # [N]
        target = env.target[index]  # [N]
        serving = env.in_service[index].numpy()  # [N]
        status = env.status[index]  # [M]
        arrived = tk.arrival[index] <= env.t  # [M]
        is_open = (arrived & (status == ACTIVE)).numpy()
        is_served = (status == IN_SERVICE).numpy()
        task_pos = tk.pos[index].numpy()  # [M, 2]
        remaining = (tk.deadline[index] - env.t).numpy()  # [M]

        self.sensing.set_offsets(pos)
        self.open_tasks.set_offsets(task_pos[is_open])
        self.open_tasks.set_array(remaining[is_open])
        self.served_tasks.set_offsets(task_pos[is_served])
        state = np.where(serving, 2, np.where(target.numpy() >= 0, 1, 0))
        self.agents.set_offsets(pos)
        self.agents.set_facecolor(AGENT_COLOURS[state])
        self.agents.set_sizes(AGENT_SIZES[state])
        arrow_colours = AGENT_COLOURS[state].copy()
        arrow_colours[serving, 3] = 0.0  # a serving UAV hovers: no heading drawn
        self.headings.set_facecolor(arrow_colours)
        self.headings.set_offsets(pos)
        self.headings.set_UVC(self.arrow * np.cos(heading), self.arrow * np.sin(heading))
        has = (target >= 0).numpy()
        goal = tk.pos[index, target.clamp_min(0)].numpy()  # [N, 2]
        self.links.set_segments(np.stack([pos[has], goal[has]], axis=1))

        sums = env.metrics.sums
        end = cfg.horizon * cfg.dt
        self.title.set_text(
            f"t = {env.t:.0f} / {end:.0f} s    completed {int(sums['completed'][index])}    "
            f"expired {int(sums['expired'][index])}    open {int(is_open.sum() + is_served.sum())}"
        )

        self.canvas.restore_region(self._background)
        for artist in self._moving:
            self.ax.draw_artist(artist)
        return np.asarray(self.canvas.buffer_rgba())[..., :3].copy()

    def palette(self, first_frame: np.ndarray) -> Image.Image:
        """A ``COLOURS``-colour GIF palette (a "P" image) fitted to ``first_frame`` plus
        swatches of every colour the moving artists can take (colour map, agent states)."""
        cmap = self.open_tasks.get_cmap()
        face = np.array(SERVED_FACE[:3]) * SERVED_FACE[3] + (1.0 - SERVED_FACE[3])
        keys = np.concatenate(
            [
                cmap(np.linspace(0.0, 1.0, 48))[:, :3],
                AGENT_COLOURS[:, :3],
                face[None],
                np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]),
            ]
        )  # [C, 3]
        swatch = np.repeat(
            np.repeat((keys * 255).astype(np.uint8)[:, None], first_frame.shape[1], axis=1),
            4,
            axis=0,
        )  # [4C, W, 3]
        source = Image.fromarray(np.concatenate([first_frame, swatch], axis=0))
        return source.quantize(
            colors=COLOURS, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE
        )

    def close(self) -> None:
        self.fig.clear()

    def __enter__(self) -> FrameRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _check_env(env: SwarmEnv, index: int) -> None:
    if not isinstance(env, SwarmEnv):
        raise ValueError(f"env must be a SwarmEnv, got {type(env).__name__}")
    if not hasattr(env, "pos"):
        raise RuntimeError("call env.reset() before rendering")
    if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < env.num_envs:
        raise ValueError(f"index must be an int in 0..{env.num_envs - 1}, got {index!r}")


def frame(env: SwarmEnv, index: int = 0) -> np.ndarray:
    """``[H, W, 3]`` uint8 RGB frame of env slot ``index`` (one-off figure; for many frames
    keep a :class:`FrameRenderer`)."""
    _check_env(env, index)
    with FrameRenderer(env.cfg) as renderer:
        return renderer.draw(env, index)


def render_episode(
    config: ScenarioConfig,
    policy: Allocator,
    seed: int,
    out_path: str,
    max_steps: int | None = None,
    fps: int = 8,
    every: int = 1,
    progress: bool = True,
) -> dict[str, float]:
    """Run one episode (``num_envs=1``, seed ``seed``) of ``policy`` and save it as a GIF.

    ``policy`` is an allocator (:class:`Allocator`, e.g. ``stagrl.policies.make_policy(name,
    config)``), stepped through the env entry point of its ``mode``. The episode runs
    ``max_steps`` steps (default and cap: the horizon). Frames are the initial state and the
    state after every ``every``-th step, so the GIF has ``1 + steps // every`` frames, shown
    at ``fps`` frames per second. The GIF is written to a temporary file next to
    ``out_path`` and renamed onto it, so ``out_path`` is either the old file or the complete
    new one. Returns the episode metrics of :meth:`SwarmEnv.episode_metrics` as floats (NaN
    where undefined) over the steps run.
    """
    _check_render_args(config, policy, max_steps, fps, every)
    steps = config.horizon if max_steps is None else min(max_steps, config.horizon)
    out_path, tmp = _temp_beside(out_path)
    try:
        metrics = _write_gif(config, policy, seed, tmp, steps, fps, every, progress)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, out_path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return metrics


def _check_render_args(config, policy, max_steps, fps, every) -> None:
    """One-line ``ValueError`` for a bad argument of :func:`render_episode`."""
    if not isinstance(config, ScenarioConfig):
        raise ValueError(f"config must be a ScenarioConfig, got {type(config).__name__}")
    if isinstance(policy, str):
        raise ValueError(f"policy must be an allocator (make_policy({policy!r}, config))")
    if max_steps is not None and (not isinstance(max_steps, int) or max_steps <= 0):
        raise ValueError(f"max_steps must be None or a positive integer, got {max_steps!r}")
    if not isinstance(fps, int | float) or not math.isfinite(fps) or fps <= 0:
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    if not isinstance(every, int) or every <= 0:
        raise ValueError(f"every must be a positive integer, got {every!r}")


def _temp_beside(out_path: str) -> tuple[str, str]:
    """``out_path`` (links resolved, its folder made) and a new temporary file beside it."""
    out_path = os.fspath(out_path)
    if os.path.islink(out_path):  # written through, as stagrl.utils.atomic_write does
        out_path = os.path.realpath(out_path)
    folder = os.path.dirname(os.path.abspath(out_path))
    os.makedirs(folder, exist_ok=True)
    # the writer's pid in the name, as atomic_write's (stagrl.outputs.remove_stale_temps)
    prefix = f".{os.path.basename(out_path)}.{os.getpid()}."
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=prefix, suffix=".tmp")
    os.close(fd)
    return out_path, tmp


def _write_gif(config, policy, seed, tmp, steps, fps, every, progress) -> dict[str, float]:
    """Run the episode of :func:`render_episode` and write its GIF to ``tmp``; returns the
    episode metrics."""
    import imageio.v3 as iio
    from tqdm import tqdm

    env = SwarmEnv(policy.env_config(config), num_envs=1)  # + any key the policy reads
    obs = env.reset(seed=seed)
    policy.reset(1, [seed])
    env_step = env.step_global if policy.mode == "global" else env.step
    with (
        FrameRenderer(env.cfg) as renderer,
        iio.imopen(tmp, "w", extension=".gif") as gif,
        tqdm(total=steps, desc="render", unit="step", disable=not progress) as bar,
    ):
        palette = None

        def emit() -> None:
            nonlocal palette
            rgb = renderer.draw(env, 0)
            if palette is None:
                palette = renderer.palette(rgb)
            index_img = np.asarray(
                Image.fromarray(rgb).quantize(palette=palette, dither=Image.Dither.NONE)
            )
            # palette-index frames with one fixed palette: Pillow then stores each frame
            # as a transparent-where-unchanged delta (fast, small) instead of re-running
            # an adaptive quantizer per frame
            gif.write(
                index_img,
                mode="L",
                palette=palette.getpalette("RGB")[: 3 * COLOURS],
                optimize=True,
                duration=1000.0 / fps,
                loop=0,
            )

        emit()
        for step in range(1, steps + 1):
            actions = policy.act(obs)  # a planner may add waypoints: (assignment, waypoint)
            obs = (env_step(*actions) if isinstance(actions, tuple) else env_step(actions))[0]
            if step % every == 0:
                emit()
            bar.update(1)
    return {k: float(v[0]) for k, v in env.episode_metrics().items()}


__all__ = ["Allocator", "FrameRenderer", "frame", "render_episode"]
