"""Pictures of motion: the skeleton walking (GIF/MP4), stills, and the paper's figure 3."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .clip import Motion
from .skeleton import side_and_base

VIEWS = {"side": (0, 0), "front": (0, 90), "top": (90, -90), "three-quarter": (20, 45)}


def pyplot():
    """matplotlib's pyplot on the Agg backend: files only, no display needed."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _bones(parents) -> list[tuple[int, int]]:
    return [(j, p) for j, p in enumerate(parents) if p >= 0]


def _setup(ax, pos: np.ndarray, view: str, path: np.ndarray | None):
    """3-D axes with matplotlib's z up: data (x, y up, z) is drawn as (x, z, y)."""
    elev, azim = VIEWS[view]
    ax.view_init(elev=elev, azim=azim)
    lo, hi = pos.reshape(-1, 3).min(0) - 20, pos.reshape(-1, 3).max(0) + 20
    lo[1] = 0
    ax.set_xlim(lo[0], hi[0]), ax.set_ylim(lo[2], hi[2]), ax.set_zlim(0, hi[1])
    gx, gz = np.meshgrid(np.linspace(lo[0], hi[0], 12), np.linspace(lo[2], hi[2], 12))
    ax.plot_wireframe(gx, gz, np.zeros_like(gx), color="0.85", linewidth=0.5)
    if path is not None:
        ax.plot(path[:, 0], path[:, 2], np.zeros(len(path)), color="tab:orange", linewidth=1)
    ax.set_box_aspect((hi[0] - lo[0], hi[2] - lo[2], hi[1]), zoom=1.2)
    for a in (ax.xaxis, ax.yaxis, ax.zaxis):
        a.set_pane_color((1, 1, 1, 0))
    ax.set_xticks([]), ax.set_yticks([]), ax.set_zticks([])


def _draw(ax, pose: np.ndarray, parents, color="tab:blue", alpha=1.0, lw=2.0):
    return [ax.plot([pose[j, 0], pose[p, 0]], [pose[j, 2], pose[p, 2]], [pose[j, 1], pose[p, 1]],
                    color=color, alpha=alpha, linewidth=lw)[0] for j, p in _bones(parents)]


def render(motion: Motion, out: str | Path, view: str = "three-quarter", frames: list[int] | None = None,
           step: int = 2, fps: float | None = None) -> Path:
    """GIF or MP4 of the skeleton (every `step`-th frame), or a PNG still of `frames`."""
    if view not in VIEWS:
        raise ValueError(f"unknown view {view!r}; views: {', '.join(VIEWS)}")
    out = Path(out)
    plt = pyplot()
    pos = motion.global_positions().numpy()
    parents = motion.skeleton.parents
    hips = 1 if motion.skeleton.parents[0] < 0 and len(motion.skeleton.children(0)) == 1 and \
        motion.skeleton.names[0] != "Hips" else 0
    path = pos[:, hips] * np.array([1, 0, 1])
    fig = plt.figure(figsize=(8, 5))
    ax = fig.add_subplot(projection="3d")
    fig.subplots_adjust(0, 0, 1, 1)
    if out.suffix.lower() == ".png":
        chosen = frames or list(np.linspace(0, motion.frames - 1, 6).astype(int))
        for f in chosen:
            if not 0 <= f < motion.frames:
                raise ValueError(f"frame {f} outside 0..{motion.frames - 1}")
        # a still is framed on the frames it shows (a stop's last steps, not the whole run up)
        lo, hi = min(chosen), max(chosen) + 1
        _setup(ax, pos[lo:hi], view, path[lo:hi])
        for k, f in enumerate(chosen):
            _draw(ax, pos[f], parents, alpha=0.3 + 0.7 * (k + 1) / len(chosen))
        fig.savefig(out, dpi=100)
        plt.close(fig)
        return out
    _setup(ax, pos, view, path)
    if out.suffix.lower() not in (".gif", ".mp4"):
        raise ValueError(f"output must end in .gif, .mp4 or .png, not {out.suffix!r}")
    from matplotlib.animation import FFMpegWriter, FuncAnimation, PillowWriter, writers
    if out.suffix.lower() == ".mp4" and not writers.is_available("ffmpeg"):
        raise ValueError("writing .mp4 needs ffmpeg on the PATH (e.g. apt-get install ffmpeg); .gif needs nothing")
    lines = _draw(ax, pos[0], parents)
    idx = list(range(0, motion.frames, step))

    def update(f):
        for ln, (j, p) in zip(lines, _bones(parents)):
            ln.set_data_3d([pos[f, j, 0], pos[f, p, 0]], [pos[f, j, 2], pos[f, p, 2]], [pos[f, j, 1], pos[f, p, 1]])
        return lines

    anim = FuncAnimation(fig, update, frames=idx, blit=False)
    rate = (fps or 1.0 / motion.frame_time) / step
    writer = PillowWriter(fps=rate) if out.suffix.lower() == ".gif" else FFMpegWriter(fps=rate)
    anim.save(out, writer=writer)
    plt.close(fig)
    return out


def overlay_figure(poses: np.ndarray, parents, out: str | Path, title: str = "") -> Path:
    """The paper's figure 3: walkers (A, F, J, 3) fixed at the hips, front and side view,
    every frame drawn faintly over the others."""
    plt = pyplot()
    pos = poses - poses[:, :, :1] * np.array([1, 0, 1])  # fix the hips on the ground plane
    fig = plt.figure(figsize=(10, 5))
    colors = plt.get_cmap("tab10")
    for k, view in enumerate(("front", "side")):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        _setup(ax, pos, view, None)
        ax.set_title(view)
        for a in range(len(pos)):
            for f in range(0, pos.shape[1], 6):
                _draw(ax, pos[a, f], parents, color=colors(a), alpha=0.15, lw=1)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return Path(out)


def render_poses(motion: Motion | dict[str, Motion], out: str | Path, frames: list[int] | None = None,
                 views: tuple[str, ...] = ("side", "front")) -> Path:
    """A PNG grid of single poses, each centred on its hips, one row per view: close
    enough to see which way elbows, knees and feet point. Left limbs are drawn orange.
    Several motions ({label: motion}, e.g. two models' clips of one seed) get a row each
    per view, the same frames side by side."""
    plt = pyplot()
    motions = motion if isinstance(motion, dict) else {"": motion}
    first = next(iter(motions.values()))
    chosen = frames or list(np.linspace(0, first.frames - 1, 6).astype(int))
    for m in motions.values():
        for f in chosen:
            if not 0 <= f < m.frames:
                raise ValueError(f"frame {f} outside 0..{m.frames - 1}")
    rows = [(label, m, view) for view in views for label, m in motions.items()]
    fig = plt.figure(figsize=(2.2 * len(chosen), 3.2 * len(rows)))
    for r, (label, m, view) in enumerate(rows):
        pos, names = m.global_positions().numpy(), m.skeleton.names
        hips = names.index("Hips") if "Hips" in names else 0
        left = [j for j, n in enumerate(names) if side_and_base(n)[0] == "L"]
        for c, f in enumerate(chosen):
            ax = fig.add_subplot(len(rows), len(chosen), r * len(chosen) + c + 1, projection="3d")
            pose = pos[f] - pos[f, hips] * np.array([1, 0, 1])
            elev, azim = VIEWS[view]
            ax.view_init(elev=elev, azim=azim)
            h = max(pose[:, 1].max(), 1.0)
            ax.set_xlim(-h / 2, h / 2), ax.set_ylim(-h / 2, h / 2), ax.set_zlim(0, h)
            ax.set_box_aspect((1, 1, 1))
            for j, p in _bones(m.skeleton.parents):
                color = "tab:orange" if j in left else "tab:blue"
                ax.plot([pose[j, 0], pose[p, 0]], [pose[j, 2], pose[p, 2]], [pose[j, 1], pose[p, 1]],
                        color=color, linewidth=2)
            ax.set_xticks([]), ax.set_yticks([]), ax.set_zticks([])
            for a in (ax.xaxis, ax.yaxis, ax.zaxis):
                a.set_pane_color((1, 1, 1, 0))
            ax.set_title(f"{label + ', ' if label else ''}frame {f}, {view}", fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return Path(out)
