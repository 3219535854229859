"""Closed-loop metrics, per episode and aggregated with 95 % bootstrap intervals over episodes.

Per control step the loop logs CARLA 0.8's two shares of the car's box (on the other lane, off
the road; :meth:`slamsteer.sim.town.Town.footprints`). From those:

- ``in_lane``: the paper's metric, the share of control steps with both shares zero. An
  episode that ends early (left the road, failed controller) counts its missing nominal steps
  as out of lane: its denominator is ``max(steps, nominal_steps)``.
- ``other_lane_share``, ``off_road_share``: the means of the two CARLA shares over the steps
  driven; ``other_lane_steps``, ``off_road_steps``: the share of steps with any of the box there.
- ``kerb_contacts``: times the box went from fully on the road to partly off it (over a kerb);
  ``building_collisions``: episodes whose box touched a building's footprint (the roofs of the
  scene's mesh, rasterised); ``left_road``: episodes that left the road (and ended there).
- PilotNet's ``autonomy`` (Bojarski et al. 2016): an intervention each time the car's centre
  goes more than ``intervention_m`` (1 m) from the lane centre (and for an episode that ends
  early), each costing ``intervention_cost_s`` (6 s): ``1 - 6 s * interventions / time``.
- ``lateral_abs_mean_m``, ``lateral_abs_p95_m`` (|offset of the box centre from the lane
  centre|), ``heading_error_abs_mean_deg``, ``steering_whiteness_deg_s`` (RMS of the steering
  rate, Codevilla et al. 2018's whiteness).

Aggregates pool the steps of all episodes (the paper's ratio of control steps); the interval
resamples whole episodes (``bootstrap`` draws, percentile interval).
"""

from __future__ import annotations

import math

import numpy as np

from slamsteer.drive.loop import EpisodeResult

#: Per-episode quantities summed over episodes before a pooled ratio is taken:
#: name -> (numerator key, denominator key).
POOLED = {
    "in_lane": ("in_lane_steps", "counted_steps"),
    "other_lane_share": ("other_lane_sum", "steps"),
    "off_road_share": ("off_road_sum", "steps"),
    "other_lane_steps": ("other_lane_any", "steps"),
    "off_road_steps": ("off_road_any", "steps"),
    "lateral_abs_mean_m": ("lateral_abs_sum", "steps"),
    "heading_error_abs_mean_deg": ("heading_abs_sum_deg", "steps"),
}


def episode_metrics(
    result: EpisodeResult, intervention_m: float = 1.0, cost_s: float = 6.0
) -> dict:
    """The metrics of one episode (see the module docstring) plus the sums the pooling needs."""
    log = result.log
    n = result.steps
    own = log["in_own_lane"].astype(bool)
    other = log["other_lane_share"].astype(np.float64)
    off = log["off_road_share"].astype(np.float64)
    lat = np.abs(log["lateral_m"].astype(np.float64))
    early = result.status in ("left_road", "failed")
    counted = max(n, result.nominal_steps) if early else n
    off_any = off > 0.0
    contacts = int(np.count_nonzero(off_any[1:] & ~off_any[:-1]) + (1 if off_any[:1].any() else 0))
    far = lat > intervention_m
    interventions = int(np.count_nonzero(far[1:] & ~far[:-1]) + (1 if far[:1].any() else 0))
    if early and not far[-1:].any():
        interventions += 1
    time_s = counted * result.dt
    steer = log["steering_rad"].astype(np.float64)
    steer = steer[np.isfinite(steer)]
    rate = np.diff(steer) / result.dt
    return {
        "name": result.episode.name,
        "kind": result.episode.kind,
        "manoeuvre": result.episode.manoeuvre,
        "variant": result.episode.variant,
        "status": result.status,
        "reason": result.reason,
        "steps": n,
        "nominal_steps": result.nominal_steps,
        "counted_steps": counted,
        "in_lane_steps": int(np.count_nonzero(own)),
        "in_lane": float(np.count_nonzero(own) / counted) if counted else 0.0,
        "other_lane_sum": float(other.sum()),
        "off_road_sum": float(off.sum()),
        "other_lane_any": int(np.count_nonzero(other > 0)),
        "off_road_any": int(np.count_nonzero(off_any)),
        "kerb_contacts": contacts,
        "building_collision": bool(result.log.get("building", np.zeros(1, bool)).any()),
        "left_road": result.status == "left_road",
        "failed": result.status == "failed",
        "completed": result.status == "completed",
        "interventions": interventions,
        "time_s": time_s,
        "autonomy": 1.0 - cost_s * interventions / time_s if time_s > 0 else 0.0,
        "lateral_abs_sum": float(lat.sum()),
        "lateral_abs_mean_m": float(lat.mean()) if n else math.nan,
        "lateral_abs_p95_m": float(np.percentile(lat, 95)) if n else math.nan,
        "heading_abs_sum_deg": float(np.degrees(np.abs(log["heading_error_rad"])).sum()),
        "steering_rate_sq_sum": float(np.sum(rate**2)),
        "steering_rate_n": int(len(rate)),
        "steering_whiteness_deg_s": float(np.degrees(np.sqrt(np.mean(rate**2))))
        if len(rate)
        else 0.0,
    }


_SUM_KEYS = (
    "in_lane_steps",
    "counted_steps",
    "steps",
    "other_lane_sum",
    "off_road_sum",
    "other_lane_any",
    "off_road_any",
    "lateral_abs_sum",
    "heading_abs_sum_deg",
    "interventions",
    "time_s",
    "kerb_contacts",
    "steering_rate_sq_sum",
    "steering_rate_n",
    "in_lane",
)
_FLAGS = ("left_road", "failed", "completed", "building_collision")


class _Pool:
    """Pooled statistics of a weighting of the episodes (bootstrap counts)."""

    def __init__(self, per: list[dict], lateral: list[np.ndarray], cost_s: float) -> None:
        self.sums = np.array([[p[k] for k in _SUM_KEYS] for p in per], np.float64)
        self.flags = np.array([[p[k] for k in _FLAGS] for p in per], np.float64)
        vals = np.concatenate(lateral) if lateral else np.zeros(0)
        owner = np.concatenate([np.full(len(v), i) for i, v in enumerate(lateral)])
        order = np.argsort(vals, kind="stable")
        self.lat_sorted, self.lat_owner = vals[order], owner[order]
        self.cost_s = cost_s

    def stats(self, w: np.ndarray) -> dict:
        s = dict(zip(_SUM_KEYS, w @ self.sums))
        out = {}
        for name, (num, den) in POOLED.items():
            out[name] = s[num] / s[den] if s[den] else math.nan
        out["autonomy"] = (
            1.0 - self.cost_s * s["interventions"] / s["time_s"] if s["time_s"] else math.nan
        )
        total = w.sum()
        out["kerb_contacts_per_episode"] = s["kerb_contacts"] / total
        for flag, v in zip(_FLAGS, w @ self.flags / total):
            out[flag] = float(v)
        out["steering_whiteness_deg_s"] = (
            math.degrees(math.sqrt(s["steering_rate_sq_sum"] / s["steering_rate_n"]))
            if s["steering_rate_n"]
            else 0.0
        )
        if len(self.lat_sorted):
            cw = np.cumsum(w[self.lat_owner])
            j = min(int(np.searchsorted(cw, 0.95 * cw[-1])), len(cw) - 1)
            out["lateral_abs_p95_m"] = float(self.lat_sorted[j])
        else:
            out["lateral_abs_p95_m"] = math.nan
        out["episode_in_lane_mean"] = s["in_lane"] / total
        return {k: float(v) for k, v in out.items()}


def aggregate(
    results: list[EpisodeResult],
    intervention_m: float = 1.0,
    cost_s: float = 6.0,
    bootstrap: int = 2000,
    seed: int = 0,
) -> dict:
    """Per-episode metrics and the pooled aggregates, each as ``{"value", "low", "high"}`` (95 %
    bootstrap percentile interval over episodes, ``bootstrap`` draws, seeded)."""
    per = [episode_metrics(r, intervention_m, cost_s) for r in results]
    if not per:
        return {"episodes": 0, "aggregate": {}, "per_episode": []}
    lateral = [np.abs(r.log["lateral_m"].astype(np.float64)) for r in results]
    n = len(per)
    pool = _Pool(per, lateral, cost_s)
    point = pool.stats(np.ones(n))
    rng = np.random.default_rng(np.random.SeedSequence([seed, 95]))
    draws = {k: [] for k in point}
    for _ in range(bootstrap):
        stats = pool.stats(np.bincount(rng.integers(0, n, n), minlength=n).astype(np.float64))
        for k, v in stats.items():
            draws[k].append(v)
    agg = {}
    for k, v in point.items():
        d = np.asarray(draws[k], np.float64)
        d = d[np.isfinite(d)]
        lo, hi = np.percentile(d, [2.5, 97.5]) if len(d) else (math.nan, math.nan)
        agg[k] = {"value": v, "low": float(lo), "high": float(hi)}
    by_manoeuvre = {}
    for m in ("left", "straight", "right"):
        w = np.array([p["manoeuvre"] == m for p in per], np.float64)
        if w.any():
            by_manoeuvre[m] = {"episodes": int(w.sum()), "in_lane": pool.stats(w)["in_lane"]}
    keep = (
        "name",
        "kind",
        "manoeuvre",
        "variant",
        "status",
        "reason",
        "steps",
        "nominal_steps",
        "in_lane",
        "kerb_contacts",
        "building_collision",
        "interventions",
        "autonomy",
        "lateral_abs_mean_m",
        "lateral_abs_p95_m",
        "steering_whiteness_deg_s",
    )
    return {
        "episodes": n,
        "aggregate": agg,
        "by_manoeuvre": by_manoeuvre,
        "per_episode": [{k: p[k] for k in keep} for p in per],
    }
