"""Pictures of the map like the paper's Fig. 1: observed occupied voxels green, predicted occupied
voxels red, frontier vertices yellow, the graph's other vertices gray, the trajectory purple.

A :class:`MapSnapshot` is a box cut out of an :class:`~occdiff.client.mapping.map.OccupancyMap` at
one moment (both views, the robot, the frontiers); the functions here only draw it, so the robot
loop can take snapshots while it runs (a fraction of a millisecond each) and draw them at the end.

Two views, both matplotlib on the Agg backend (no display needed):

- **top-down**: each map column coloured by what it holds above the floor (walls, furniture:
  dark green observed / red predicted) or at the floor (light green / light red), light gray
  where only free space was observed, white where nothing is known;
- **oblique**: occupied voxel centres projected at an angle, drawn far to near (painter's order)
  with square markers and height shading — a fast stand-in for a 3D voxel render.

Frames and units: map frame, metres; snapshot arrays are ``[z, x, y]`` like cubes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN

if TYPE_CHECKING:
    from occdiff.client.mapping.map import OccupancyMap

__all__ = ["MapSnapshot", "draw_oblique", "draw_topdown", "metric_series", "plot_metrics", "render_overview",
           "render_snapshot", "take_snapshot"]

F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]

GREEN = np.array([0.13, 0.59, 0.25])
LIGHT_GREEN = np.array([0.70, 0.87, 0.60])
RED = np.array([0.84, 0.10, 0.11])
LIGHT_RED = np.array([0.99, 0.70, 0.62])
FREE_GRAY = np.array([0.90, 0.90, 0.90])
UNKNOWN_WHITE = np.array([1.0, 1.0, 1.0])
YELLOW = "#ffd700"
PURPLE = "#7b2cbf"
VERTEX_GRAY = "#8c8c8c"
MAX_OBLIQUE_PIXELS = 1400  # longest side of the oblique raster: fast, and finer than the figure


@dataclass
class MapSnapshot:
    """A box of the map at one moment.

    Attributes:
        lo: lattice index ``(ix, iy, iz)`` of the box's min corner.
        resolution: voxel edge, metres.
        sensor: ``[z, x, y]`` uint8 ternary, the sensor-only view (BL).
        merged: ``[z, x, y]`` uint8 ternary, the merged view (observed + predictions).
        robot: ``(3,)`` sensor position, or None.
        trajectory: ``(M, 3)`` sensor positions so far.
        frontiers: ``(K, 3)`` selected frontier positions.
        vertices: ``(V, 3)`` graph vertices of the frontier search.
        cubes: ``(origin, (nz, nx, ny), kind)`` of the prediction cubes to outline (kind ``"rc"``/``"fc"``).
        title: caption.
        pose_index: the pose the snapshot was taken at (-1: none).
    """

    lo: tuple[int, int, int]
    resolution: float
    sensor: U8
    merged: U8
    robot: F64 | None = None
    trajectory: F64 = field(default_factory=lambda: np.zeros((0, 3)))
    frontiers: F64 = field(default_factory=lambda: np.zeros((0, 3)))
    vertices: F64 = field(default_factory=lambda: np.zeros((0, 3)))
    cubes: list[tuple[tuple[int, int, int], tuple[int, int, int], str]] = field(default_factory=list)
    title: str = ""
    pose_index: int = -1

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(x0, x1, y0, y1)`` metres of the box."""
        nz, nx, ny = self.sensor.shape
        r = self.resolution
        return (self.lo[0] * r, (self.lo[0] + nx) * r, self.lo[1] * r, (self.lo[1] + ny) * r)


def take_snapshot(occupancy_map: OccupancyMap, lo: tuple[int, int, int], shape: tuple[int, int, int],
                  **kw: Any) -> MapSnapshot:
    """Cut both views of the box ``shape = (nz, nx, ny)`` at lattice ``lo`` (``kw``: the other fields)."""
    sensor = occupancy_map.cut_box(lo, shape, "sensor")
    merged = occupancy_map.cut_box(lo, shape, "merged")
    return MapSnapshot(tuple(int(v) for v in lo), occupancy_map.resolution, sensor, merged, **kw)  # type: ignore[arg-type]


def _floor_layer(snap: MapSnapshot) -> int:
    """Box z index of the floor: the most occupied layer below the robot (or overall)."""
    occ = snap.sensor == OCCUPIED
    counts = occ.sum(axis=(1, 2))
    limit = len(counts)
    if snap.robot is not None:
        limit = int(math.floor(snap.robot[2] / snap.resolution)) - snap.lo[2] - 3  # 0.3 m below the sensor
        limit = max(1, min(len(counts), limit))
    if counts[:limit].max(initial=0) == 0:
        return 0
    return int(np.argmax(counts[:limit]))


def _inside(snap: MapSnapshot, pts: F64) -> F64:
    """``pts`` with the rows outside the box's x-y extent set to NaN (a line drawn through them breaks)."""
    x0, x1, y0, y1 = snap.extent
    out = np.array(pts, dtype=np.float64).reshape(-1, 3)
    out[~((out[:, 0] >= x0) & (out[:, 0] <= x1) & (out[:, 1] >= y0) & (out[:, 1] <= y1))] = np.nan
    return out


def _masks(snap: MapSnapshot, predicted: bool) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
    """(observed occupied, predicted occupied) ``[z, x, y]``."""
    obs = snap.sensor == OCCUPIED
    if not predicted:
        return obs, np.zeros_like(obs)
    return obs, (snap.merged == OCCUPIED) & (snap.sensor == UNKNOWN)


def topdown_image(snap: MapSnapshot, *, predicted: bool = True) -> npt.NDArray[np.float64]:
    """``(ny, nx, 3)`` RGB image (row 0 = lowest y) of the box seen from above."""
    obs, pred = _masks(snap, predicted)
    k = _floor_layer(snap)
    floor = slice(max(0, k - 1), k + 2)
    above = slice(k + 2, None)
    wall_o = obs[above].any(axis=0)
    wall_p = pred[above].any(axis=0) & ~wall_o
    floor_o = obs[floor].any(axis=0) & ~wall_o & ~wall_p
    floor_p = pred[floor].any(axis=0) & ~wall_o & ~wall_p & ~floor_o
    seen = (snap.sensor == FREE).any(axis=0)
    if predicted:
        seen |= (snap.merged == FREE).any(axis=0)
    img = np.empty((*wall_o.shape, 3))
    img[:] = UNKNOWN_WHITE
    img[seen] = FREE_GRAY
    img[floor_p] = LIGHT_RED
    img[floor_o] = LIGHT_GREEN
    img[wall_p] = RED
    img[wall_o] = GREEN
    return img.transpose(1, 0, 2)  # [x, y] -> rows y, columns x


def draw_topdown(ax: Any, snap: MapSnapshot, *, predicted: bool = True, graph: bool = True) -> None:
    """Draw ``snap`` from above on the matplotlib axes ``ax`` (metres, map frame)."""
    from matplotlib.patches import Rectangle

    ax.imshow(topdown_image(snap, predicted=predicted), origin="lower", extent=snap.extent, interpolation="nearest")
    r = snap.resolution
    if predicted:
        for origin, (_nz, nx, ny), kind in snap.cubes:
            ax.add_patch(Rectangle((origin[0] * r, origin[1] * r), nx * r, ny * r, fill=False, lw=0.8,
                                   ls="--", ec="#1f78b4" if kind == "rc" else "#ff7f00"))
    if len(snap.trajectory):
        ax.plot(snap.trajectory[:, 0], snap.trajectory[:, 1], color=PURPLE, lw=1.2)
    if graph and len(snap.vertices):
        ax.scatter(snap.vertices[:, 0], snap.vertices[:, 1], s=3, c=VERTEX_GRAY, lw=0)
    if graph and len(snap.frontiers):
        ax.scatter(snap.frontiers[:, 0], snap.frontiers[:, 1], s=60, c=YELLOW, edgecolors="black", lw=0.8,
                   zorder=5)
    if snap.robot is not None:
        ax.scatter([snap.robot[0]], [snap.robot[1]], s=40, marker="^", c="black", zorder=6)
    x0, x1, y0, y1 = snap.extent
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def _project(xyz: F64, azimuth_deg: float, elevation_deg: float) -> tuple[F64, F64, F64]:
    """Screen ``(u, v)`` and depth (larger = farther) of map points for a camera looking down."""
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    ca, sa, ce, se = math.cos(a), math.sin(a), math.cos(e), math.sin(e)
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    u = ca * x - sa * y
    w = sa * x + ca * y  # horizontal distance away from the camera
    v = se * w + ce * z
    depth = ce * w - se * z
    return u, v, depth


def _splat(u: F64, v: F64, depth: F64, col: F64, size: tuple[float, float], voxel: float) -> F64:
    """RGBA image of points drawn as squares about a voxel wide, nearest in front (a z-buffer)."""
    px = voxel / 2.0  # two pixels per voxel edge
    scale = max(size) / px
    if scale > MAX_OBLIQUE_PIXELS:
        px *= scale / MAX_OBLIQUE_PIXELS
    w, h = int(size[0] / px) + 3, int(size[1] / px) + 3
    img = np.zeros((h, w, 4))
    if len(u) == 0:
        return img
    side = max(1, int(round(voxel / px)))
    iu = np.clip((u / px).astype(np.int64), 0, w - 1)
    iv = np.clip((v / px).astype(np.int64), 0, h - 1)
    du, dv = np.meshgrid(np.arange(side), np.arange(side), indexing="ij")
    pix = ((np.clip(iv[:, None] + dv.ravel(), 0, h - 1)) * w + np.clip(iu[:, None] + du.ravel(), 0, w - 1)).ravel()
    d = np.repeat(depth, side * side)
    c = np.repeat(np.arange(len(u)), side * side)
    order = np.lexsort((d, pix))  # by pixel, nearest first
    pix, c = pix[order], c[order]
    first = np.ones(len(pix), dtype=bool)
    first[1:] = pix[1:] != pix[:-1]
    flat = img.reshape(-1, 4)
    flat[pix[first], :3] = col[c[first]]
    flat[pix[first], 3] = 1.0
    return img


def draw_oblique(ax: Any, snap: MapSnapshot, *, predicted: bool = True, azimuth_deg: float = 30.0,
                 elevation_deg: float = 50.0) -> None:
    """Draw the occupied voxels of ``snap`` in an oblique projection on ``ax``."""
    obs, pred = _masks(snap, predicted)
    k = _floor_layer(snap)
    pts, cols = [], []
    for mask, base in ((obs, GREEN), (pred, RED)):
        z, x, y = np.nonzero(mask)
        if len(z) == 0:
            continue
        xyz = (np.stack([x, y, z], axis=1) + np.asarray(snap.lo) + 0.5) * snap.resolution
        shade = 0.55 + 0.45 * np.clip((z - k) / max(1, mask.shape[0] - k), 0, 1)
        pts.append(xyz)
        cols.append(np.clip(base[None, :] * shade[:, None] + (1 - shade[:, None]) * 0.05, 0, 1))
    traj, frontiers, vertices = (_inside(snap, a) for a in (snap.trajectory, snap.frontiers, snap.vertices))
    extra = [a[np.isfinite(a[:, 0])] for a in (traj, frontiers, vertices)]
    extra = [a for a in extra if len(a)]
    if not pts and not extra:
        ax.set_axis_off()
        return
    xyz = np.concatenate(pts) if pts else np.zeros((0, 3))
    col = np.concatenate(cols) if cols else np.zeros((0, 3))
    u, v, depth = _project(xyz, azimuth_deg, elevation_deg)
    # frame what is drawn (voxels, trajectory, graph), not the whole box: empty box corners waste the panel
    frame = np.concatenate([xyz] + [a for a in extra])
    fu_, fv_, _ = _project(frame, azimuth_deg, elevation_deg)
    pad = 4 * snap.resolution
    u0, u1 = float(fu_.min()) - pad, float(fu_.max()) + pad
    v0, v1 = float(fv_.min()) - pad, float(fv_.max()) + pad
    img = _splat(u - u0, v - v0, depth, col, (u1 - u0, v1 - v0), snap.resolution)
    ax.imshow(img, origin="lower", extent=(u0, u1, v0, v1), interpolation="nearest")
    floor_z = (snap.lo[2] + k + 1) * snap.resolution
    if len(traj):
        traj[:, 2] = floor_z + 0.05
        tu, tv, _ = _project(traj, azimuth_deg, elevation_deg)
        ax.plot(tu, tv, color=PURPLE, lw=1.5, zorder=4)
    if len(vertices):
        vu, vv, _ = _project(vertices, azimuth_deg, elevation_deg)
        ax.scatter(vu, vv, s=4, c=VERTEX_GRAY, lw=0, zorder=4)
    if len(frontiers):
        fu, fv, _ = _project(frontiers, azimuth_deg, elevation_deg)
        ax.scatter(fu, fv, s=70, c=YELLOW, edgecolors="black", lw=0.8, zorder=5)
    ax.set_xlim(u0, u1)
    ax.set_ylim(v0, v1)
    ax.set_aspect("equal")
    ax.set_axis_off()


def _figure(ncols: int, width: float, height: float) -> tuple[Any, Any]:
    # a bare Figure renders with Agg and leaves pyplot's global state (and the user's backend) alone
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=110)
    axes = fig.subplots(1, ncols, squeeze=False)[0]
    return fig, axes


def _rgb(c: F64) -> tuple[float, float, float]:
    return (float(c[0]), float(c[1]), float(c[2]))


def _legend(fig: Any) -> None:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [Patch(color=_rgb(GREEN), label="observed occupied"), Patch(color=_rgb(RED), label="predicted occupied"),
               Patch(color=_rgb(LIGHT_GREEN), label="observed floor"), Patch(color=_rgb(LIGHT_RED), label="predicted floor"),
               Patch(color=_rgb(FREE_GRAY), label="observed free"),
               Line2D([], [], color=PURPLE, label="trajectory"),
               Line2D([], [], ls="", marker="o", mfc=YELLOW, mec="black", label="frontier"),
               Line2D([], [], ls="", marker="o", mfc=VERTEX_GRAY, mec=VERTEX_GRAY, ms=3, label="graph vertex")]
    fig.legend(handles=handles, loc="lower center", ncol=8, fontsize=7, frameon=False)


def _save(fig: Any, title: str, path: str | Path, *, top: float, bottom: float, wspace: float) -> Path:
    if title:
        fig.suptitle(title, fontsize=10)
    _legend(fig)
    fig.subplots_adjust(left=0.05, right=0.99, top=top, bottom=bottom, wspace=wspace)
    out = Path(path)
    fig.savefig(out)
    return out


def render_snapshot(snap: MapSnapshot, path: str | Path) -> Path:
    """One Fig.-1-like panel row: sensor only (top-down), merged (top-down), merged (oblique)."""
    fig, (a, b, c) = _figure(3, 15.0, 5.4)
    draw_topdown(a, snap, predicted=False, graph=False)
    a.set_title("sensor only (BL)", fontsize=9)
    draw_topdown(b, snap, predicted=True)
    b.set_title("merged with predictions; frontiers", fontsize=9)
    draw_oblique(c, snap, predicted=True)
    c.set_title("merged, oblique view", fontsize=9)
    return _save(fig, snap.title, path, top=0.9, bottom=0.14, wspace=0.18)


def render_overview(snap: MapSnapshot, path: str | Path, *, truth: U8 | None = None) -> Path:
    """The whole map from above: sensor only, merged and (given ``truth``, a ternary box of the
    same shape) the ground truth."""
    n = 3 if truth is not None else 2
    nz, nx, ny = snap.sensor.shape
    width = 6.0 * n
    fig, axes = _figure(n, width, 6.0 * max(0.5, min(2.0, ny / max(nx, 1))) + 0.8)
    draw_topdown(axes[0], snap, predicted=False, graph=False)
    axes[0].set_title("sensor only (BL)", fontsize=9)
    draw_topdown(axes[1], snap, predicted=True)
    axes[1].set_title("merged with predictions", fontsize=9)
    if truth is not None:
        gt = MapSnapshot(snap.lo, snap.resolution, truth, truth, robot=snap.robot, trajectory=snap.trajectory)
        draw_topdown(axes[2], gt, predicted=False, graph=False)
        axes[2].set_title("ground truth", fontsize=9)
    return _save(fig, snap.title, path, top=0.92, bottom=0.12, wspace=0.15)


def metric_series(history: Sequence[Mapping[str, Any]], region: str, method: str,
                  metric: str) -> tuple[list[int], list[float]]:
    """One metric of one method over the run: the poses and values of the robot loop's metric records
    (``{"pose": i, region: {method: {metric: value}}}``) that hold it."""
    xs: list[int] = []
    ys: list[float] = []
    for rec in history:
        v = rec.get(region, {}).get(method, {}).get(metric)
        if v is not None:
            xs.append(rec["pose"])
            ys.append(v)
    return xs, ys


def plot_metrics(history: Sequence[Mapping[str, Any]], path: str | Path, *, region: str = "explored") -> Path:
    """IoU, precision and recall of occupied voxels over the run, sensor only vs each merge method.

    ``history``: the robot loop's metric records (``{"pose": i, region: {"bl": {...}, "pmm": {...}}}``).
    """
    fig, axes = _figure(3, 13.0, 3.6)
    names: list[str] = []
    for rec in history:
        for k in rec.get(region, {}):
            if k not in names:
                names.append(k)
    styles = {"bl": ("black", "-"), "pmm": ("#d7191c", "-"), "osmm": ("#2b83ba", "--")}
    for ax, metric in zip(axes, ("iou", "precision", "recall"), strict=True):
        for name in names:
            xs, ys = metric_series(history, region, name, metric)
            color, ls = styles.get(name, (None, "-"))
            label = "sensor only (BL)" if name == "bl" else f"merged ({name.upper()})"
            ax.plot(xs, ys, color=color, ls=ls, label=label, lw=1.4)
        ax.set_title(f"{metric} of occupied voxels ({region} region)", fontsize=9)
        ax.set_xlabel("pose")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.subplots_adjust(left=0.05, right=0.99, top=0.9, bottom=0.16, wspace=0.22)
    out = Path(path)
    fig.savefig(out)
    return out
