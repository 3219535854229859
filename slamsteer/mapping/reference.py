"""The reference run of a map: the centermost of its runs (paper section 2.3, DESIGN.md
section 3).

For every run A and every other run B, the lateral distance of each frame of A to the closest
point of B's path is averaged over the frames of A that lie alongside B; a run's score is the sum
of its averages over all other runs, and the run with the smallest sum is the reference. The map
owns this choice (``Map.reference_run``, ``reference.json``); the labels read it.

Scale: comparing every pair of whole laps costs 14 ms a pair on this machine, hours at 1,000 runs.
:func:`choose_reference` therefore compares every pair exactly only up to
:data:`EXHAUSTIVE_MAX_RUNS` runs (:func:`choose_reference_exhaustive`, the rule as written above).
With more runs it screens and refines: every pair is first compared on a few sample frames of the
run (one per :data:`SCREEN_STEP_M` of path, weighted by the frames it stands for), which
estimates each run's sum, and an error indicator per pair (how far each sample lies from its
neighbours along the run: a curve, a one-frame jump, the end of the other path inside a stretch).
Then every run that could still be the smallest is compared exactly with every other run (the
same computation frame by frame as the exhaustive rule, so its rows and sum equal the exhaustive
table's to the last bit), and the smallest exact sum wins. "Could be": its screened sum less its
error bound is at most the smallest exact sum; the bound is :data:`SCREEN_SPREAD_SHARE` of its
indicator plus :data:`SCREEN_PAIR_ERROR_M` a partner, the latter widened to twice the largest
error beyond the indicator seen on the runs compared exactly. When no run is left within the
bound, the :data:`SCREEN_AUDIT_RUNS` runs nearest to it are compared exactly too (an audit of the
bound on the next contenders) and the search goes on if their errors widen it.

No bound is proven: the rule has no distance cap, and the heading test and the nearest-vertex
candidates let one frame's distance jump between neighbouring frames, so no sample of frames
bounds the others. The answer differs from the exhaustive rule's only if a run never compared
exactly has a screening error above its bound and above twice the errors seen on the audited
runs beside it; ``reference.json``'s ``screen`` entry records the bound and the errors seen.
"""

from __future__ import annotations

import numpy as np

from slamsteer.errors import UserError
from slamsteer.paths import (
    ArcPath,
    GroundPlane,
    PathIndex,
    check_trajectory,
    estimate_ground_plane,
    path_directions,
)

#: A run lies alongside another when at least this fraction of its frames do.
MIN_ALONGSIDE = 0.2
#: Up to this many runs every pair is compared exactly (4,032 pairs: about a minute of whole
#: laps at 14 ms a pair): every map short of fleet scale gets the rule as written, bit for bit;
#: the screen (whose exactness is not proven, above) only where the exact rule costs hours.
EXHAUSTIVE_MAX_RUNS = 64
#: Screening: one sample frame per this much path length (m) of the run being compared.
SCREEN_STEP_M = 10.0
#: The runs still contending are screened again at this step (m) before any is compared
#: exactly (the midpoint rule's error falls with the step squared: 16 times less at a quarter).
SCREEN_FINE_STEP_M = 2.5
#: Assumed bound (m) on the screen's error of one pair's mean lateral distance beyond its share
#: of the indicator; widened to twice the largest such error seen on the runs compared exactly.
SCREEN_PAIR_ERROR_M = 0.002
#: Share of the screen's error indicator (:func:`_sample_spread`) taken as the bound of a run's
#: screening error on top of :data:`SCREEN_PAIR_ERROR_M`: the largest error measured on lap3 and
#: the tests' drivers was 0.074 of the indicator (10 m stretches).
SCREEN_SPREAD_SHARE = 0.15
#: A pair whose screened alongside fraction is within this of :data:`MIN_ALONGSIDE` is compared
#: exactly before the partner counts are taken.
SCREEN_FRACTION_MARGIN = 0.1
#: When no run is left within the bound, this many more (the nearest to it) are compared exactly
#: as an audit of the bound: their screening errors widen it if larger; then the search stops.
SCREEN_AUDIT_RUNS = 2
#: Query rows per closest-point call (bounds the working memory: about 2 KB a row).
CHUNK_ROWS = 5000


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


def choose_reference_exhaustive(
    trajectories: dict[str, np.ndarray],
    plane: GroundPlane | None = None,
    max_heading_diff_deg: float = 60.0,
) -> tuple[str, dict]:
    """The centermost run, every pair compared (the rule as written; quadratic in the runs):
    smallest sum over the other runs of its mean lateral distance to them.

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
        "among the runs alongside the most others: sum over those runs of the mean "
        "|lateral distance| of this run's frames to "
        "the closest point of the other run's path; smallest sum = centermost = reference"
    )
    return reference, table


def choose_reference(
    trajectories: dict[str, np.ndarray],
    plane: GroundPlane | None = None,
    max_heading_diff_deg: float = 60.0,
    exhaustive_max_runs: int = EXHAUSTIVE_MAX_RUNS,
    screen_step_m: float = SCREEN_STEP_M,
    pair_error_m: float = SCREEN_PAIR_ERROR_M,
) -> tuple[str, dict]:
    """The centermost run: smallest sum over the other runs of its mean lateral distance to them.

    ``trajectories``: run name -> (N, 4, 4) ``world_from_cam`` in one shared frame (the map).
    Up to ``exhaustive_max_runs`` runs: :func:`choose_reference_exhaustive` (its table). More:
    screen and refine (module docstring), the same rule and answer; its table holds
    ``mean_lateral_m`` and ``alongside_fraction`` only for the runs compared exactly (the keys
    of those rows), ``partners`` and ``sum_m`` for every run (exact for those runs, the screen's
    estimate for the others) and ``screen`` (step, bounds, which runs were compared exactly,
    the largest screening error seen). UserError if no run lies alongside another.
    """
    if not trajectories:
        raise UserError("choose_reference: no runs given")
    if len(trajectories) <= max(exhaustive_max_runs, 1):
        return choose_reference_exhaustive(trajectories, plane, max_heading_diff_deg)
    return _choose_screened(trajectories, plane, max_heading_diff_deg, screen_step_m, pair_error_m)


def _closest_rows(
    index: PathIndex, xy: np.ndarray, dirs: np.ndarray, max_heading_diff_deg: float
) -> tuple[np.ndarray, np.ndarray]:
    """(|lateral| (M,), alongside (M,)) of M query rows on one path, in chunks of
    :data:`CHUNK_ROWS` (each row's result is independent of the others)."""
    lat = np.empty(len(xy))
    ok = np.empty(len(xy), dtype=bool)
    for i in range(0, len(xy), CHUNK_ROWS):
        cp = index.closest(xy[i : i + CHUNK_ROWS], dirs[i : i + CHUNK_ROWS], max_heading_diff_deg)
        lat[i : i + CHUNK_ROWS] = cp.lateral
        ok[i : i + CHUNK_ROWS] = cp.alongside
    return lat, ok


def _screen_samples(path: ArcPath, step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(frame indices (K,), weights (K,)): the path cut into stretches of ``step_m`` of path
    length, one frame in the middle of each stretch (by frame count), weighted by its frames."""
    stretch = np.floor(path.s / step_m).astype(np.int64)
    starts = np.concatenate([[0], np.flatnonzero(np.diff(stretch)) + 1])
    counts = np.diff(np.concatenate([starts, [len(stretch)]]))
    return starts + counts // 2, counts.astype(np.float64)


def _sample_spread(
    v: np.ndarray, ok: np.ndarray, prev: np.ndarray, nxt: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Error indicator of the screen, per sample row: how far the frames its stretch stands for
    may be from it (m), judged by its neighbours along the same run (``prev``/``nxt``: row j-1 /
    j+1 belongs to the same run). Alongside with both neighbours alongside: the sample's
    distance from their average (catches a curve and a one-frame jump at the sample); next to a
    neighbour that is not alongside (the run ends beside the other path inside this stretch):
    its whole value; not alongside next to one that is: the neighbour's value; at a run's end:
    the difference to its one neighbour. ``v`` (M,) |lateral| (m), ``ok`` (M,) alongside.
    Returns ``(spread (M,) m, border (M,) bool)``: border rows are where alongside changes."""
    vp = np.concatenate([[0.0], v[:-1]])
    vn = np.concatenate([v[1:], [0.0]])
    okp = np.concatenate([[False], ok[:-1]]) & prev
    okn = np.concatenate([ok[1:], [False]]) & nxt
    border = (prev & (okp != ok)) | (nxt & (okn != ok))
    inner = np.where(
        okp & okn,
        np.abs(v - (vp + vn) / 2),
        np.where(okp, np.abs(v - vp), np.where(okn, np.abs(v - vn), 0.0)),
    )
    d = np.where(ok, np.where(border, v, inner), np.maximum(vp * okp, vn * okn))
    return d, border


def _choose_screened(
    trajectories: dict[str, np.ndarray],
    plane: GroundPlane | None,
    max_heading_diff_deg: float,
    step_m: float,
    pair_error_m: float,
    fine_step_m: float = SCREEN_FINE_STEP_M,
) -> tuple[str, dict]:
    """Screen and refine (module docstring); same answer and row values as the exhaustive rule."""
    names = sorted(trajectories)
    n = len(names)
    poses = {a: check_trajectory(a, trajectories[a]) for a in names}
    plane = plane or estimate_ground_plane(poses.values())
    paths = [ArcPath.from_xy(plane.to_2d(poses[a][:, :3, 3])) for a in names]
    del poses
    index = [PathIndex(p) for p in paths]
    dirs = [path_directions(p) for p in paths]
    frames = np.array([len(p.xy) for p in paths], dtype=np.float64)
    work = {"query_rows": 0}  # closest-point queries made (the every-pair rule: frames x (n - 1))

    def screen(rows: list[int], step: float) -> tuple[np.ndarray, ...]:
        """The sample frames (one per ``step`` m) of the runs ``rows`` against every path, one
        query per path: ``(frac, mean, spread, edge)`` (len(rows), n): alongside fraction,
        mean |lateral| (m, NaN if none), its error indicator (m, :func:`_sample_spread`) and
        the share of frames in stretches where alongside changes; also the sample count."""
        k = len(rows)
        picks = [_screen_samples(paths[a], step) for a in rows]
        owner = np.concatenate([np.full(len(i), r) for r, (i, _) in enumerate(picks)])
        s_xy = np.concatenate([paths[a].xy[i] for a, (i, _) in zip(rows, picks)])
        s_dir = np.concatenate([dirs[a][i] for a, (i, _) in zip(rows, picks)])
        s_w = np.concatenate([w for _, w in picks])
        f = np.zeros((k, n))
        m = np.full((k, n), np.nan)
        sp = np.zeros((k, n))
        e = np.zeros((k, n))
        prev = np.concatenate([[False], owner[1:] == owner[:-1]])  # row j-1 is the same run's
        nxt = np.concatenate([owner[:-1] == owner[1:], [False]])
        count = frames[rows]
        work["query_rows"] += len(owner) * n
        for b in range(n):
            lat, ok = _closest_rows(index[b], s_xy, s_dir, max_heading_diff_deg)
            v = np.abs(lat)
            w_ok = np.bincount(owner, weights=s_w * ok, minlength=k)
            w_lat = np.bincount(owner, weights=s_w * ok * v, minlength=k)
            d, border = _sample_spread(v, ok, prev, nxt)
            w_d = np.bincount(owner, weights=s_w * d, minlength=k)
            e[:, b] = np.bincount(owner, weights=s_w * border, minlength=k) / count
            f[:, b] = w_ok / count
            with np.errstate(invalid="ignore", divide="ignore"):
                m[:, b] = np.where(w_ok > 0, w_lat / w_ok, np.nan)
                sp[:, b] = np.where(w_ok > 0, w_d / w_ok, 0.0)
        return f, m, sp, e, len(owner)

    # [a, b]: alongside fraction of a's frames on b's path, their mean |lateral| (m, NaN if
    # none), its error indicator (m), the share of a's frames where alongside changes
    frac, mean, spread, edge, sample_frames = screen(list(range(n)), step_m)
    np.fill_diagonal(frac, 0.0)
    np.fill_diagonal(mean, np.nan)
    screened_frac = frac.copy()
    exact = np.zeros((n, n), dtype=bool)  # pairs whose frac and mean are exact

    def exact_rows(rows: list[int]) -> None:
        """Exact mean and fraction of every pair (a, b), a in ``rows``: a's frames on b."""
        xy = np.concatenate([paths[a].xy for a in rows])
        dr = np.concatenate([dirs[a] for a in rows])
        edges = np.concatenate([[0], np.cumsum([len(paths[a].xy) for a in rows])])
        work["query_rows"] += len(xy) * n
        for b in range(n):
            lat, ok = _closest_rows(index[b], xy, dr, max_heading_diff_deg)
            for a, lo, hi in zip(rows, edges[:-1], edges[1:]):
                if a != b:
                    set_exact(a, b, lat[lo:hi], ok[lo:hi])

    def set_exact(a: int, b: int, lat: np.ndarray, ok: np.ndarray) -> None:
        mean[a, b] = float(np.abs(lat[ok]).mean()) if ok.any() else np.nan
        frac[a, b] = float(ok.mean())
        spread[a, b] = 0.0
        exact[a, b] = True

    # pairs near the partner threshold: exact before the partner counts
    off = ~np.eye(n, dtype=bool)
    near = np.abs(frac - MIN_ALONGSIDE) < np.maximum(SCREEN_FRACTION_MARGIN, 2 * edge)
    unsure = np.argwhere(off & near)
    for a, b in unsure:
        lat, ok = _closest_rows(index[b], paths[a].xy, dirs[a], max_heading_diff_deg)
        set_exact(int(a), int(b), lat, ok)
        work["query_rows"] += len(lat)

    def partner_matrix() -> np.ndarray:
        return off & ~np.isnan(mean) & (frac >= MIN_ALONGSIDE)

    screened_partner = partner_matrix()
    partners = screened_partner.sum(axis=1)
    most = int(partners.max())
    if most == 0:
        raise UserError(
            f"runs {', '.join(names)}: no run lies alongside another; cannot choose a reference"
        )
    screened_sum = np.where(screened_partner, np.nan_to_num(mean), 0.0).sum(axis=1)
    # the screen's error bound of each run's sum beyond the per-pair one: a share of its indicator
    screened_spread = np.where(screened_partner, spread, 0.0).sum(axis=1) * SCREEN_SPREAD_SHARE

    refined: dict[int, float] = {}  # run -> exact sum, summed as the exhaustive rule sums
    fallback = False
    observed = 0.0  # largest |exact - screened| sum per partner seen on refined runs
    unexplained = 0.0  # the same beyond the run's share of its error indicator
    bound = pair_error_m
    est, spr = screened_sum.copy(), screened_spread.copy()  # at the finest screen of each run
    fine: list[int] = []  # runs screened again at fine_step_m

    def screen_fine(rows: list[int]) -> None:
        """Screen ``rows`` again at ``fine_step_m``: their sums over the same partners, finer."""
        _, m, sp, _, _ = screen(rows, fine_step_m)
        for r, a in enumerate(rows):
            row = screened_partner[a]
            m_a = np.where(exact[a], mean[a], m[r])
            est[a] = np.where(row, np.nan_to_num(m_a), 0.0).sum()
            spr[a] = np.where(row & ~exact[a], sp[r], 0.0).sum() * SCREEN_SPREAD_SHARE
            fine.append(a)

    competing = partners == most
    audit = False  # the last exact round was an audit (module docstring)
    while True:
        low = est - spr  # the least each run's exact sum may be
        if any(partners[a] == most for a in refined):
            best = min(s for a, s in refined.items() if partners[a] == most)
        else:  # the most the smallest exact sum may be
            best = (est + spr)[competing].min() + bound * most
        rest = sorted((low[a], a) for a in np.flatnonzero(competing) if a not in refined)
        contenders = [int(a) for s, a in rest if s - bound * most <= best]
        coarse = [a for a in contenders if a not in fine]
        if coarse:  # the cheaper look first
            screen_fine(coarse)
            continue
        if contenders:
            todo, audit = contenders, False
        elif not audit:  # audit the runs nearest to contending; stop if they widen nothing
            todo, audit = [int(a) for _, a in rest[:SCREEN_AUDIT_RUNS]], True
        else:
            break
        if not todo:
            break
        exact_rows(todo)
        for a in todo:
            row = partner_matrix()[a]
            if not np.array_equal(row, screened_partner[a]):
                fallback = True  # a screened fraction erred past the margin: compare all
            refined[a] = float(sum(float(mean[a, b]) for b in np.flatnonzero(row)))
            error = abs(refined[a] - est[a])
            observed = max(observed, error / max(most, 1))
            unexplained = max(unexplained, (error - spr[a]) / max(most, 1))
        if fallback:
            todo = [a for a in range(n) if a not in refined]
            exact_rows(todo)
            for a in todo:
                refined[a] = float(
                    sum(float(mean[a, b]) for b in np.flatnonzero(partner_matrix()[a]))
                )
            break
        bound = max(pair_error_m, 2 * unexplained)
    if fallback:  # exact everywhere: the exhaustive rule's partner counts and sums
        partners = partner_matrix().sum(axis=1)
        most = int(partners.max())
    if most == 0:
        raise UserError(
            f"runs {', '.join(names)}: no run lies alongside another; cannot choose a reference"
        )
    reference = names[min((s, a) for a, s in refined.items() if partners[a] == most)[1]]

    def value(x: float) -> float | None:
        return None if np.isnan(x) else float(x)

    rows = sorted(refined)
    sums = {
        names[a]: refined[a] if a in refined else (float(est[a]) if partners[a] else None)
        for a in range(n)
    }
    table = {
        "mean_lateral_m": {
            names[a]: {names[b]: value(mean[a, b]) for b in range(n) if b != a} for a in rows
        },
        "alongside_fraction": {
            names[a]: {names[b]: float(frac[a, b]) for b in range(n) if b != a} for a in rows
        },
        "ground_plane": plane.as_dict(),
        "partners": {names[a]: int(partners[a]) for a in range(n)},
        "sum_m": sums,
        "screen": {
            "step_m": step_m,
            "sample_frames": int(sample_frames),
            "fine_step_m": fine_step_m,
            "fine_runs": [names[a] for a in sorted(fine)],
            "pair_error_bound_m": bound,
            "largest_pair_error_seen_m": observed,
            "largest_pair_error_beyond_indicator_m": max(unexplained, 0.0),
            "fraction_margin": SCREEN_FRACTION_MARGIN,
            "largest_fraction_error_seen": float(
                np.abs(frac - screened_frac)[exact].max() if exact.any() else 0.0
            ),
            "exact_runs": [names[a] for a in rows],
            "audit_runs": SCREEN_AUDIT_RUNS,
            "screened_sum_m": {names[a]: float(est[a]) for a in range(n)},
            "screened_spread_m": {names[a]: float(spr[a]) for a in range(n)},
            "spread_share": SCREEN_SPREAD_SHARE,
            "exact_pairs": int(exact.sum()),
            "query_rows": work["query_rows"],
            "query_rows_every_pair": int(frames.sum() * (n - 1)),
            "fallback_to_every_pair": fallback,
        },
        "rule": (
            "among the runs alongside the most others: sum over those runs of the mean "
            "|lateral distance| of this run's frames to "
            "the closest point of the other run's path; smallest sum = centermost = reference "
            "(screened, then exact for every run that could be smallest)"
        ),
    }
    return reference, table
