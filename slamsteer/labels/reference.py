"""Closest points on a path, lateral distances between runs, and the reference choice.

The reference trajectory (paper section 2.3, DESIGN.md section 3) is the centermost run of a road
section: for every run A and every other run B, the lateral distance of each frame of A to the
closest point of B's path is averaged over the frames of A that lie alongside B; a run's score is
the sum of its averages over all other runs, and the run with the smallest sum is the reference.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from slamsteer.errors import UserError
from slamsteer.labels.local import GroundPlane, estimate_ground_plane
from slamsteer.labels.pairs import ArcPath

#: Nearest path vertices examined per query (their two adjacent segments each).
K_CANDIDATES = 8
#: A run lies alongside another when at least this fraction of its frames do.
MIN_ALONGSIDE = 0.2


@dataclass
class ClosestPoints:
    """Closest points of M query positions on a path.

    ``s`` (M,) path length of the closest point (m); ``distance`` (M,) Euclidean distance to it
    (m; inf where no segment passed the heading test); ``lateral`` (M,) signed offset of the query
    from the path (m, positive = LEFT of the path's direction); ``alongside`` (M,) bool: the foot
    of the perpendicular lies on the path (not before its start or past its end) and the distance
    is finite.
    """

    s: np.ndarray
    distance: np.ndarray
    lateral: np.ndarray
    alongside: np.ndarray


class PathIndex:
    """A path with a k-d tree over its vertices for closest-point queries."""

    def __init__(self, path: ArcPath):
        self.path = path
        self.points = path.xy[path.knots]
        self.s_knots = path.s[path.knots]
        seg = np.diff(self.points, axis=0)
        self.seg_len = np.linalg.norm(seg, axis=1)
        self.seg_dir = seg / self.seg_len[:, None] if len(seg) else seg
        self.tree = cKDTree(self.points)

    def closest(
        self, xy: np.ndarray, dirs: np.ndarray | None = None, max_heading_diff_deg: float = 180.0
    ) -> ClosestPoints:
        """Closest points of (M, 2) positions on the path (polyline through the frames).

        With ``dirs`` (M, 2) unit motion directions, only path segments whose direction is
        within ``max_heading_diff_deg`` of the query's count (so a crossing road at an
        intersection or the opposite leg of a loop is never taken); NaN directions disable the test.
        """
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        m, nseg = len(xy), len(self.seg_len)
        if nseg == 0:
            d = np.linalg.norm(xy - self.points[0], axis=1)
            return ClosestPoints(np.zeros(m), d, np.zeros(m), np.zeros(m, dtype=bool))
        k = min(K_CANDIDATES, len(self.points))
        _, idx = self.tree.query(xy, k=k)
        idx = np.asarray(idx).reshape(m, k)
        cand = np.clip(np.concatenate([idx - 1, idx], axis=1), 0, nseg - 1)
        start, direction, length = self.points[cand], self.seg_dir[cand], self.seg_len[cand]
        rel = xy[:, None, :] - start
        t_raw = (rel * direction).sum(axis=-1)
        t = np.clip(t_raw, 0.0, length)
        foot = start + t[..., None] * direction
        dist = np.linalg.norm(xy[:, None, :] - foot, axis=-1)
        if dirs is not None:
            cos = (direction * np.asarray(dirs)[:, None, :]).sum(axis=-1)
            reject = cos < np.cos(np.radians(max_heading_diff_deg)) - 1e-12
            dist = np.where(reject & np.isfinite(cos), np.inf, dist)
        best = np.argmin(dist, axis=1)
        rows = np.arange(m)
        seg_b, t_b, traw_b = cand[rows, best], t[rows, best], t_raw[rows, best]
        dist_b = dist[rows, best]
        dir_b, rel_b = direction[rows, best], rel[rows, best]
        lateral = dir_b[:, 0] * rel_b[:, 1] - dir_b[:, 1] * rel_b[:, 0]
        eps = 1e-9
        alongside = np.isfinite(dist_b)
        alongside &= ~((seg_b == 0) & (traw_b < -eps))
        alongside &= ~((seg_b == nseg - 1) & (traw_b > self.seg_len[seg_b] + eps))
        return ClosestPoints(self.s_knots[seg_b] + t_b, dist_b, lateral, alongside)


def path_directions(path: ArcPath, half_window_m: float = 0.5) -> np.ndarray:
    """(N, 2) unit direction of motion at every frame: the chord over +-``half_window_m``."""
    ahead = path.at(np.minimum(path.s + half_window_m, path.length))
    behind = path.at(np.maximum(path.s - half_window_m, 0.0))
    chord = ahead - behind
    norm = np.linalg.norm(chord, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(norm > 1e-9, chord / norm, np.nan)


def check_trajectory(name: str, world_from_cam: np.ndarray) -> np.ndarray:
    """(N, 4, 4) float64 of a run's poses, or a UserError naming the run (shape, NaN)."""
    poses = np.asarray(world_from_cam, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise UserError(
            f"run {name}: poses must be a non-empty (N, 4, 4) array, got shape {poses.shape}"
        )
    bad = ~np.isfinite(poses).all(axis=(1, 2))
    if bad.any():
        raise UserError(
            f"run {name}: pose of frame {int(np.flatnonzero(bad)[0])} is NaN or infinite "
            f"({int(bad.sum())} such frames)"
        )
    return poses


def lateral_distance_table(
    trajectories: dict[str, np.ndarray],
    plane: GroundPlane | None = None,
    max_heading_diff_deg: float = 60.0,
) -> dict:
    """Mean lateral distance (m) of each run's frames to each other run's path.

    Returns ``{"mean_lateral_m": {a: {b: m or None}}, "alongside_fraction": {a: {b: f}}}``;
    None where no frame of ``a`` lies alongside ``b``.
    """
    names = list(trajectories)
    poses = {n: check_trajectory(n, trajectories[n]) for n in names}
    plane = plane or estimate_ground_plane(poses.values())
    paths = {n: ArcPath.from_xy(plane.to_2d(poses[n][:, :3, 3])) for n in names}
    index = {n: PathIndex(p) for n, p in paths.items()}
    dirs = {n: path_directions(p) for n, p in paths.items()}
    mean: dict[str, dict[str, float | None]] = {a: {} for a in names}
    frac: dict[str, dict[str, float]] = {a: {} for a in names}
    for a in names:
        for b in names:
            if a == b:
                continue
            cp = index[b].closest(paths[a].xy, dirs[a], max_heading_diff_deg)
            ok = cp.alongside
            mean[a][b] = float(np.abs(cp.lateral[ok]).mean()) if ok.any() else None
            frac[a][b] = float(ok.mean())
    return {"mean_lateral_m": mean, "alongside_fraction": frac, "ground_plane": plane.as_dict()}


def choose_reference(
    trajectories: dict[str, np.ndarray],
    plane: GroundPlane | None = None,
    max_heading_diff_deg: float = 60.0,
) -> tuple[str, dict]:
    """The centermost run: smallest sum over the other runs of its mean lateral distance to them.

    ``trajectories``: run name -> (N, 4, 4) ``world_from_cam`` in one shared frame (the map).
    Returns ``(name, table)``; ``table`` holds ``mean_lateral_m`` (run -> other run -> metres),
    ``alongside_fraction``, ``partners`` (run -> how many other runs it lies alongside, i.e. with
    at least :data:`MIN_ALONGSIDE` of its frames beside their path), ``sum_m`` (run -> sum of its
    mean distances to its partners, None without partners), ``reference`` and ``rule``. Only
    runs with the most partners compete (a run that shares less road would win by omission); ties
    go to the first name in sorted order. UserError if no run lies alongside another.
    """
    if not trajectories:
        raise UserError("choose_reference: no runs given")
    names = sorted(trajectories)
    if len(names) == 1:
        check_trajectory(names[0], trajectories[names[0]])
        table = {
            "mean_lateral_m": {names[0]: {}},
            "alongside_fraction": {names[0]: {}},
            "partners": {names[0]: 0},
            "sum_m": {names[0]: 0.0},
        }
        reference = names[0]
    else:
        table = lateral_distance_table(
            {n: trajectories[n] for n in names}, plane, max_heading_diff_deg
        )
        partners = {
            a: [
                b
                for b, v in table["mean_lateral_m"][a].items()
                if v is not None and table["alongside_fraction"][a][b] >= MIN_ALONGSIDE
            ]
            for a in names
        }
        table["partners"] = {a: len(p) for a, p in partners.items()}
        table["sum_m"] = {
            a: float(sum(table["mean_lateral_m"][a][b] for b in p)) if p else None
            for a, p in partners.items()
        }
        most = max(table["partners"].values())
        if most == 0:
            raise UserError(
                f"runs {', '.join(names)}: no run lies alongside another; cannot choose a reference"
            )
        reference = min((table["sum_m"][a], a) for a in names if table["partners"][a] == most)[1]
    table["rule"] = (
        "among the runs alongside the most others: sum over those runs of the mean |lateral "
        "distance| of this run's frames to the closest point of the other run's path; smallest sum "
        "= centermost = reference"
    )
    return reference, table
