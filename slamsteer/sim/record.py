"""Record stereo drives through a town: the autopilot drives, the renderer draws, PNGs are
written in the background.

Output (DESIGN.md section 5), one folder per drive ``DIR/run_000``, ``DIR/run_001``, ...::

    image_2/%06d.png  image_3/%06d.png  left / right RGB
    calib.txt           P2:/P3: lines (StereoCalib.to_kitti_text())
    times.txt           one timestamp a line, seconds (frame / fps)
    meta.json           town, route, weather, seeds, driver, rig, vehicle (VehicleParams:
                        wheelbase_m, length_m, width_m, ...), fps, size, version,
                        ``complete`` flag, frame count
    gt/poses.txt        KITTI, world_from_cam of the LEFT camera, a line a frame
    gt/poses_tum.txt    the same as TUM (t x y z qx qy qz qw), for evo
    gt/vehicle.csv      frame,time,x,y,yaw,speed,steering_rad,lateral_offset_m,route_s_m
                        (+ autopilot_steering_rad,perturbation_rad with noise injection)

``gt/vehicle.csv``: ``x``, ``y`` (m), ``yaw`` (rad) are the REAR AXLE on the ground (the vehicle
frame origin), ``speed`` m/s, ``steering_rad`` the front-wheel angle (positive left) applied from
that frame on, ``lateral_offset_m`` the rear axle's offset from the lane centre (positive left),
``route_s_m`` its arc length along the route (unwrapped). ``DIR/config.yaml`` holds the
:class:`RecordConfig`.

Noise injection (``noise_share`` > 0; off by default, and then every file is byte-identical to a
recording made before the option existed): over about ``noise_share`` of the time the car
executes a seeded triangular perturbation (:class:`slamsteer.sim.autopilot.SteeringNoise`), added
to the autopilot's steering (``noise_mode`` ``add``) or to the path's feed-forward steering with
the autopilot's feedback off (``drift``: the error builds up, then the autopilot recovers);
``steering_rad`` is then the EXECUTED angle, ``autopilot_steering_rad`` the autopilot's clean
command from the (perturbed) state (the label a recovery policy needs), ``perturbation_rad`` the
difference (0 outside a stretch); all rad, positive LEFT,
``steering_rad = clamp(autopilot_steering_rad + perturbation_rad, ±max_steer)``.
``meta.json`` ``steering_noise`` holds the settings and the stretches (start s, duration s,
peak rad); in mode ``drift`` also the road guard's ``band_m`` (the car box may fill this band,
m from the lane centre, positive left: the road less :data:`NOISE_ROAD_MARGIN_M`; outside it the
stretch is handed back to the autopilot) and the ``released`` stretches (start s, release s).
Measured on the studies' 15 oracle laps of town1 at share 0.2 (``python -m eval.noise_coverage
--studies --runs 15``): ``add`` with 0.5-2 s, 0.1-0.4 rad moves the car at most 0.51 m off its
path (per stretch median 0.24 m) and puts some of the box off the road on 197 of 22,369
frames; ``drift`` with 1.5-3 s, 0.03-0.08 rad per stretch median 0.41 m / 5.7 deg, 90th
percentile 0.86 m / 10.4 deg, max 1.69 m, 9 of 22,375 frames with 2 % of the box over the
outer kerb of a left turn (the guard takes the box corners straight ahead of the rear axle's
lane frame, so in a turn it misses the lane's curving away under the front corner).

Resume and refusal. A run's ``meta.json`` is written first with ``complete: false`` and rewritten
(atomically) with ``complete: true`` only after the last PNG is on disk, so readers
(:func:`slamsteer.io.sequence.open_sequence`) refuse a half-written run. The whole drive is
simulated before rendering (no images needed; a ~6,000-frame lap of town1 takes 1-4 s on the
shared 2-core machine), so the car's state at frame k is reproducible: an interrupted run with
the same config continues after its last complete frame (both PNGs exist and end with the PNG
``IEND`` chunk), rounded down to a batch boundary, and re-renders everything after it; the
result is byte-identical to an uninterrupted recording. A folder holding a different recording
(another town file, weather, seed or content setting) is refused unless ``overwrite``.

PNGs are encoded and written by a thread pool (``cv2.imencode`` releases the GIL) while the
renderer draws the next batch; each file is written to a temp name and renamed (no fsync per
frame, for speed; a truncated file is caught by the IEND check on resume).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
from pydantic import Field, field_validator, model_serializer

import slamsteer
from slamsteer.camera import StereoRig
from slamsteer.config import StageConfig
from slamsteer.errors import UserError
from slamsteer.io.atomic import write_json, write_text
from slamsteer.io.poses import write_kitti_poses, write_tum_poses
from slamsteer.io.recording import read_meta
from slamsteer.sim.autopilot import (
    Autopilot,
    AutopilotConfig,
    DriveLog,
    Driver,
    DriverPath,
    SteeringNoise,
    simulate_drive,
    start_state,
)
from slamsteer.sim.vehicle import VehicleParams

#: Bytes every complete PNG ends with (the IEND chunk: length 0, type, CRC).
PNG_TAIL = b"\x00\x00\x00\x00IEND\xaeB`\x82"
RUN_PREFIX = "run_"


class RecordConfig(StageConfig):
    """Config of ``slamsteer record`` (saved as ``DIR/config.yaml``).

    ``seconds``: length of every run (None: one whole lap of the route, or its end when open).
    ``size``: square image side in pixels. ``png_compression`` 0-9 (zlib level; 1 is faster
    than OpenCV's default 3 for about 5% more disk) and ``workers`` (PNG writer threads) change
    speed only, never pixels. ``batch`` (stereo pairs per render call) is part of a recording's
    identity: the renderer's pixels differ by a grey level or two in a few pixels with a
    tile's place in its batch, so a run is resumed only with the batch it was started with.
    ``rig``: ``square`` (``size`` x ``size``, ``hfov_deg``, ``baseline``) or ``kitti``
    (:meth:`slamsteer.camera.StereoRig.kitti`, 1241x376; ``size``, ``hfov_deg`` and
    ``baseline`` must then keep their defaults). ``start_m``: every run starts this far along
    the route (metres) instead of a random offset in ``[0, start_spread_m)``.
    ``noise_share``: share of the time with a steering perturbation (0: none, the default);
    ``noise_duration_s`` (min, max) length of a perturbation in seconds, ``noise_amplitude_rad``
    (min, max) its peak in rad of steering (sign random), ``noise_mode`` ``add`` (added to the
    autopilot's command) or ``drift`` (the autopilot's feedback off during a stretch, the car
    executes the path's feed-forward plus the perturbation); see the module docstring.
    """

    town: str = "town1"
    runs: int = Field(5, ge=1, le=1000)
    weather: str = "CloudyNoon"
    seconds: float | None = Field(None, gt=0.0)
    seed: int = Field(0, ge=0)
    fps: float = Field(30.0, gt=0.0, le=240.0)
    size: int = Field(512, ge=16, le=4096)
    hfov_deg: float = Field(90.0, gt=10.0, lt=170.0)
    baseline: float = Field(0.5, gt=0.0)
    cruise_speed: float = Field(5.0, gt=0.0, le=15.0)
    max_preference: float = Field(0.6, ge=0.0, le=1.0)
    start_spread_m: float = Field(10.0, ge=0.0)
    png_compression: int = Field(1, ge=0, le=9)
    workers: int = Field(2, ge=1, le=32)
    batch: int = Field(4, ge=1, le=16)
    rig: Literal["square", "kitti"] = "square"
    start_m: float | None = Field(None, ge=0.0)
    noise_share: float = Field(0.0, ge=0.0, le=0.8)
    noise_duration_s: tuple[float, float] = (0.5, 2.0)
    noise_amplitude_rad: tuple[float, float] = (0.1, 0.4)
    noise_mode: Literal["add", "drift"] = "add"

    @field_validator("noise_duration_s")
    @classmethod
    def _duration_range(cls, value: tuple[float, float]) -> tuple[float, float]:
        if not 0.0 < value[0] <= value[1]:
            raise ValueError("must be (min, max) seconds with 0 < min <= max")
        return value

    @field_validator("noise_amplitude_rad")
    @classmethod
    def _amplitude_range(cls, value: tuple[float, float]) -> tuple[float, float]:
        if not 0.0 <= value[0] <= value[1] <= 0.5:
            raise ValueError("must be (min, max) rad with 0 <= min <= max <= 0.5")
        return value

    @model_serializer(mode="wrap")
    def _without_default_noise(self, handler) -> dict[str, Any]:
        """Every dump (``model_dump``, JSON, ``config.yaml``, :meth:`content_keys`) leaves out the
        noise settings while noise is off: they change nothing then, and recordings, configs and
        step hashes (``eval/studies/data.py`` hashes ``model_dump``) made before the option
        existed stay what they were, to the byte."""
        keys = handler(self)
        if self.noise_share == 0.0:
            for key in ("noise_share", "noise_duration_s", "noise_amplitude_rad", "noise_mode"):
                keys.pop(key, None)
        elif self.noise_mode == "add":  # the mode added later: recordings made before keep theirs
            keys.pop("noise_mode", None)
        return keys

    @field_validator("town", "weather")
    @classmethod
    def _not_empty(cls, value: str) -> str:
        if not value.strip():
            raise ValueError("must not be empty")
        return value

    def content_keys(self) -> dict[str, Any]:
        """The settings that change a run's content (all but ``runs``, ``png_compression`` and
        ``workers``)."""
        skip = {"runs", "png_compression", "workers"}
        keys = {k: v for k, v in self.model_dump(mode="json").items() if k not in skip}
        # settings added later are left out at their defaults, so older recordings still resume
        for key, default in (("rig", "square"), ("start_m", None)):
            if keys[key] == default:
                del keys[key]
        return keys


class RendererLike(Protocol):
    """What the recorder needs of :class:`slamsteer.sim.render.Renderer` (batched render)."""

    def render(
        self,
        world_from_cam: np.ndarray,
        weather: Any = ...,
        seed: Any = ...,
        frame: Any = ...,
        *,
        K: np.ndarray | None = ...,
        width: int | None = ...,
        height: int | None = ...,
        eye: Any = ...,
    ) -> Any: ...

    def close(self) -> None: ...


@dataclass
class RunPlan:
    """Everything about run ``index`` that exists before a pixel is drawn.

    ``world_from_vehicle`` / ``world_from_left`` (N, 4, 4): rear axle on the ground / left
    camera (OpenCV frame) per frame.
    """

    index: int
    name: str
    seed: int
    driver: Driver
    start_s: float
    log: DriveLog
    world_from_vehicle: np.ndarray
    world_from_left: np.ndarray
    world_from_right: np.ndarray
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    noise: dict | None = None  # settings and stretches of the steering noise, None without

    @property
    def frames(self) -> int:
        return len(self.log)


#: Mixed into a run's seed for its steering-noise schedule (the other draws stay as they were).
NOISE_STREAM = 0x6E6F6973

#: Road guard of the ``drift`` noise mode (m): a stretch is released to the autopilot once the
#: car box comes this close to the road's edge (the right kerb of the right-hand lane, or the
#: far side of the other lane), so that the recovery overshoot stays on the road.
NOISE_ROAD_MARGIN_M = 0.25


def noise_band(lane_width: float) -> tuple[float, float]:
    """The (right, left) band (m from the lane centre, positive left) the car box may fill
    during a ``drift`` stretch on a two-lane road of ``lane_width`` m lanes."""
    return (-lane_width / 2.0 + NOISE_ROAD_MARGIN_M, 1.5 * lane_width - NOISE_ROAD_MARGIN_M)


def run_seed(seed: int, index: int) -> int:
    """The seed of run ``index`` of a recording with ``seed`` (drivers, start, rain and noise)."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


def make_rig(config: RecordConfig) -> StereoRig:
    """The :class:`~slamsteer.camera.StereoRig` of a config (its default mount at the front,
    or the KITTI-like rig)."""
    if config.rig == "kitti":
        fields = RecordConfig.model_fields
        changed = [
            k for k in ("size", "hfov_deg", "baseline") if getattr(config, k) != fields[k].default
        ]
        if changed:
            raise UserError(
                "the kitti rig has its own image size, field of view and baseline; "
                f"leave {', '.join(changed)} at the default"
            )
        return StereoRig.kitti()
    return StereoRig(
        width=config.size, height=config.size, hfov_deg=config.hfov_deg, baseline=config.baseline
    )


def default_renderer(town, width: int, height: int, K: np.ndarray) -> RendererLike:
    """The real renderer (:class:`slamsteer.sim.render.Renderer`) of ``town.scene()``."""
    from slamsteer.sim.render import Renderer

    return Renderer(town.scene(), width, height, K)


def plan_run(
    config: RecordConfig, index: int, town, route, rig, params: VehicleParams | None = None
) -> RunPlan:
    """Draw run ``index``'s driver and start from the seed and simulate its whole drive."""
    params = params or VehicleParams()
    seed = run_seed(config.seed, index)
    rng = np.random.default_rng(seed)
    driver = Driver.from_seed(rng.integers(2**32), max_preference=config.max_preference)
    start_s = float(rng.uniform(0.0, config.start_spread_m)) if config.start_spread_m > 0 else 0.0
    if config.start_m is not None:
        start_s = float(config.start_m)
    ap_config = AutopilotConfig(cruise_speed=config.cruise_speed)
    path = DriverPath.build(route, driver, town.lane_width, params, ap_config)
    autopilot = Autopilot(path, params, ap_config)
    n_frames = None if config.seconds is None else max(1, round(config.seconds * config.fps))
    distance = route.length if config.seconds is None else None
    noise = None
    if config.noise_share > 0.0:
        noise = SteeringNoise(
            config.noise_share,
            config.noise_duration_s,
            config.noise_amplitude_rad,
            np.random.SeedSequence([seed, NOISE_STREAM]),
            mode=config.noise_mode,
            band_m=noise_band(town.lane_width) if config.noise_mode == "drift" else None,
        )
    log = simulate_drive(
        autopilot,
        start_state(path, start_s, config.cruise_speed),
        start_s,
        config.fps,
        n_frames=n_frames,
        distance=distance,
        noise=noise,
    )
    if len(log) == 0:
        raise UserError(
            f"town {town.name!r}: the route is too short to drive ({route.length:.1f} m)"
        )
    wfv = log.world_from_vehicle()
    noise_meta = None
    if noise is not None:
        end = len(log) / config.fps
        noise_meta = {
            **noise.as_dict(),
            "perturbed_frames": int(np.count_nonzero(log.perturbation)),
            "stretches": noise.events(end).tolist(),
            "stretch_columns": ["start_s", "duration_s", "peak_rad"],
        }
        if noise.mode == "drift":  # stretches the road guard handed back early: (start, at) s
            noise_meta["released"] = [list(r) for r in noise.releases]
    return RunPlan(
        index,
        f"{RUN_PREFIX}{index:03d}",
        seed,
        path.driver,
        start_s,
        log,
        wfv,
        rig.world_from_left(wfv),
        rig.world_from_right(wfv),
        params,
        noise_meta,
    )


# ----------------------------------------------------------------------------- files


def png_complete(path: Path) -> bool:
    """Whether ``path`` is a whole PNG file (exists and ends with the IEND chunk)."""
    try:
        size = path.stat().st_size
        if size < 57:
            return False
        with open(path, "rb") as handle:
            handle.seek(size - len(PNG_TAIL))
            return handle.read() == PNG_TAIL
    except OSError:
        return False


def frame_name(k: int) -> str:
    return f"{k:06d}.png"


def complete_prefix(run_dir: Path, frames: int) -> int:
    """Number of leading frames whose left AND right PNGs are complete."""
    for k in range(frames):
        name = frame_name(k)
        if not (
            png_complete(run_dir / "image_2" / name) and png_complete(run_dir / "image_3" / name)
        ):
            return k
    return frames


def _write_png(path: Path, rgb: np.ndarray, compression: int) -> None:
    import cv2

    ok, buf = cv2.imencode(
        ".png", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, compression]
    )
    if not ok:
        raise OSError(f"{path}: could not encode PNG")
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as handle:
        handle.write(buf.tobytes())
    os.replace(tmp, path)


class FrameWriter:
    """PNG writes on a thread pool with a bounded queue (at most ``max_pending`` images in RAM)."""

    def __init__(self, workers: int, compression: int, max_pending: int | None = None) -> None:
        self.pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="png")
        self.compression = compression
        self.max_pending = max_pending or 4 * workers + 4
        self.pending: deque[Future] = deque()
        self.bytes_written = 0

    def submit(self, path: Path, rgb: np.ndarray) -> None:
        while len(self.pending) >= self.max_pending:
            self.pending.popleft().result()
        self.pending.append(self.pool.submit(_write_png, path, rgb, self.compression))

    def drain(self) -> None:
        """Wait for every queued write; re-raises the first write error."""
        while self.pending:
            self.pending.popleft().result()

    def close(self, failed: bool = False) -> None:
        """Finish the queued writes (so an interrupted run keeps every frame it drew) and stop
        the threads. After a failure, write errors are not raised again."""
        try:
            self.drain()
        except Exception:
            if not failed:
                raise
        finally:
            self.pool.shutdown(wait=True)


def town_file_sha256(town) -> str | None:
    """SHA-256 of the town's file, so a changed town file counts as a different recording."""
    source = getattr(town, "_source", None) or getattr(town, "source", None)
    if source and Path(source).is_file():
        return hashlib.sha256(Path(source).read_bytes()).hexdigest()
    return None


def identity(config: RecordConfig, index: int, town) -> dict[str, Any]:
    """What must match for a run folder to be resumed or reused: content settings, run index,
    town file hash and the recorder's format version."""
    return {
        "config": config.content_keys(),
        "run_index": index,
        "town_sha256": town_file_sha256(town),
        "format": 1,
    }


def _read_meta(run_dir: Path) -> dict | None:
    """The run's ``meta.json``; None without one, {} when it is unreadable."""
    if not (run_dir / "meta.json").is_file():
        return None
    try:
        return read_meta(run_dir)
    except (OSError, UserError):
        return {}


def _differences(old: dict, new: dict) -> list[str]:
    out = []
    oc, nc = old.get("config", {}), new.get("config", {})
    for key in sorted(set(oc) | set(nc)):
        if oc.get(key) != nc.get(key):
            out.append(f"{key} {oc.get(key)!r} -> {nc.get(key)!r}")
    for key in ("run_index", "town_sha256", "format"):
        if key != "config" and old.get(key) != new.get(key):
            out.append(
                "town file changed"
                if key == "town_sha256"
                else f"{key} {old.get(key)!r} -> {new.get(key)!r}"
            )
    return out


def check_run_dir(run_dir: Path, ident: dict) -> str:
    """State of a run folder for a recording ``ident``: ``"new"`` (absent or empty),
    ``"same"`` (same identity: resume or skip) or a one-line reason it holds something else."""
    if not run_dir.exists():
        return "new"
    if not run_dir.is_dir():
        return "is a file, not a run folder"
    if not any(run_dir.iterdir()):
        return "new"
    meta = _read_meta(run_dir)
    if meta is None:
        return "holds files but no meta.json (not a slamsteer recording)"
    if not meta:
        return "meta.json is unreadable"
    old = meta.get("identity")
    if not isinstance(old, dict):
        return "meta.json has no recording identity"
    diff = _differences(old, ident)
    return "same" if not diff else "holds a different recording (" + "; ".join(diff) + ")"


def _vehicle_csv(log: DriveLog) -> str:
    noisy = log.autopilot_steering is not None
    extra = ",autopilot_steering_rad,perturbation_rad" if noisy else ""
    lines = [f"frame,time,x,y,yaw,speed,steering_rad,lateral_offset_m,route_s_m{extra}\n"]
    for k in range(len(log)):
        tail = f",{log.autopilot_steering[k]:.9f},{log.perturbation[k]:.9f}" if noisy else ""
        lines.append(
            f"{k},{log.time[k]:.6f},{log.x[k]:.6f},{log.y[k]:.6f},{log.yaw[k]:.9f},"
            f"{log.speed[k]:.6f},{log.steering[k]:.9f},{log.lateral[k]:.6f},"
            f"{log.route_s[k]:.6f}{tail}\n"
        )
    return "".join(lines)


def _meta(
    config: RecordConfig,
    plan: RunPlan,
    town,
    route,
    rig,
    ident: dict,
    complete: bool,
    extra: dict | None = None,
) -> dict:
    log = plan.log
    meta = {
        "complete": complete,
        "frames": plan.frames,
        "town": town.name,
        "town_seed": getattr(town, "seed", None),
        "route": {
            "nodes": list(getattr(route, "nodes", []) or []),
            "length_m": route.length,
            "closed": route.closed,
            "start_s_m": plan.start_s,
            "distance_m": float(log.route_s[-1] - log.route_s[0]) if len(log) else 0.0,
        },
        "weather": config.weather,
        "seed": plan.seed,
        "record_seed": config.seed,
        "run_index": plan.index,
        "driver": plan.driver.as_dict(),
        "vehicle": plan.vehicle.to_dict(),
        "camera_rig": {
            **rig.to_dict(),
            "K": rig.K.tolist(),
            "vehicle_frame": "x forward, y left, z up, origin on the ground under the rear axle",
        },
        "fps": config.fps,
        "image_size": [rig.width, rig.height],
        "duration_s": plan.frames / config.fps,
        "cruise_speed_mps": config.cruise_speed,
        "slamsteer_version": slamsteer.__version__,
        "gt_vehicle_csv": "x,y,yaw of the rear axle on the ground; lateral_offset_m of the rear "
        "axle from the lane centre, positive left; steering_rad positive left",
        "identity": ident,
    }
    if plan.noise is not None:
        meta["steering_noise"] = plan.noise
        meta["gt_vehicle_csv"] += (
            "; steering_rad is the EXECUTED angle = clamp(autopilot_steering_rad + "
            "perturbation_rad), autopilot_steering_rad the autopilot's clean command"
        )
    meta.update(extra or {})
    return meta


def _write_run_files(
    run_dir: Path, config: RecordConfig, plan: RunPlan, town, route, rig, ident: dict
) -> None:
    """meta.json (complete: false) first, then calibration, times and ground truth."""
    (run_dir / "image_2").mkdir(parents=True, exist_ok=True)
    (run_dir / "image_3").mkdir(parents=True, exist_ok=True)
    write_json(run_dir / "meta.json", _meta(config, plan, town, route, rig, ident, False))
    write_text(run_dir / "calib.txt", rig.calib.to_kitti_text())
    write_text(run_dir / "times.txt", "".join(f"{t:.6f}\n" for t in plan.log.time))
    write_kitti_poses(run_dir / "gt" / "poses.txt", plan.world_from_left)
    write_tum_poses(run_dir / "gt" / "poses_tum.txt", plan.log.time, plan.world_from_left)
    write_text(run_dir / "gt" / "vehicle.csv", _vehicle_csv(plan.log))


def _remove_temp_files(run_dir: Path) -> None:
    for sub in ("image_2", "image_3"):
        folder = run_dir / sub
        if folder.is_dir():
            for tmp in folder.glob(".*.tmp"):
                tmp.unlink(missing_ok=True)


@dataclass
class RunResult:
    """What :func:`record` did with one run: ``status`` is ``recorded``, ``resumed`` or
    ``skipped`` (already complete); ``rendered`` frames drawn now; ``seconds`` wall time of
    rendering and writing; ``bytes`` size of the run folder."""

    path: Path
    status: str
    frames: int
    rendered: int
    seconds: float
    bytes: int


def folder_bytes(path: Path) -> int:
    """Total size (bytes) of the files under ``path``."""
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def prepare_record(
    config: RecordConfig, out: str | os.PathLike, overwrite: bool = False, town=None
) -> Any:
    """Check every run folder of a recording into ``out`` (also stale ones beyond
    ``config.runs``) before anything is written: UserError for unknown names, refused folders
    and folders another task is writing (a lock file, :mod:`slamsteer.io.lock`); with
    ``overwrite`` remove the refused ones. Then create ``out`` with its ``config.yaml``.
    Returns the town (``town`` or ``load_town(config.town)``)."""
    from slamsteer.io.lock import refuse_if_locked
    from slamsteer.sim.weather import get_weather

    out = Path(out)
    get_weather(config.weather)
    if town is None:
        from slamsteer.sim.town import load_town

        town = load_town(config.town)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: exists and is not a folder")
    wanted = {f"{RUN_PREFIX}{i:03d}": i for i in range(config.runs)}
    existing = sorted(p for p in out.glob(f"{RUN_PREFIX}*")) if out.is_dir() else []
    doomed: list[Path] = []
    for run_dir in sorted(set(existing) | {out / n for n in wanted}):
        index = wanted.get(run_dir.name)
        if index is None:
            try:
                index = int(run_dir.name[len(RUN_PREFIX) :])
            except ValueError:
                continue
        refuse_if_locked(run_dir)
        state = check_run_dir(run_dir, identity(config, index, town))
        if state in ("new", "same"):
            continue
        if not overwrite:
            raise UserError(f"{run_dir}: {state}; pass --overwrite to replace it")
        doomed.append(run_dir)
    for run_dir in doomed:
        shutil.rmtree(run_dir) if run_dir.is_dir() else run_dir.unlink()
    out.mkdir(parents=True, exist_ok=True)
    config.save(out / "config.yaml")
    return town


def record(
    config: RecordConfig,
    out: str | os.PathLike,
    overwrite: bool = False,
    progress: bool | None = None,
    town=None,
    renderer_factory: Callable[..., RendererLike] | None = None,
    stop_after: int | None = None,
) -> list[RunResult]:
    """Record ``config.runs`` drives into ``out/run_000`` ...; see the module docstring.

    ``town``: a loaded town (default ``load_town(config.town)``); ``renderer_factory(town,
    width, height, K)`` builds the renderer (default :func:`default_renderer`), created only if
    some frame must be drawn. ``progress``: tqdm bars (None: only on a
    terminal). ``stop_after``: raise KeyboardInterrupt after that many rendered frames (to test
    interruption). Raises :class:`UserError` for unknown names and refused folders; nothing is
    written before every run folder has been checked (:func:`prepare_record`).
    """
    out = Path(out)
    town = prepare_record(config, out, overwrite, town)
    renderers: list[RendererLike] = []
    rendered = [0]

    def renderer(rig: StereoRig) -> RendererLike:
        if not renderers:
            renderers.append(
                (renderer_factory or default_renderer)(town, rig.width, rig.height, rig.K)
            )
        return renderers[0]

    def tick() -> None:
        rendered[0] += 1
        if stop_after is not None and rendered[0] >= stop_after:
            raise KeyboardInterrupt(f"stop_after={stop_after}")

    from slamsteer.io.lock import run_lock

    results = []
    try:
        for index in range(config.runs):
            run_dir = out / f"{RUN_PREFIX}{index:03d}"
            with run_lock(run_dir, f"record {run_dir.name}"):  # readers refuse it meanwhile
                results.append(record_run(config, out, index, progress, town, renderer, tick))
        return results
    finally:
        for r in renderers:
            r.close()


def record_run(
    config: RecordConfig,
    out: str | os.PathLike,
    index: int,
    progress: bool | None = None,
    town=None,
    renderer: Callable[[StereoRig], RendererLike] | None = None,
    tick: Callable[[], None] | None = None,
) -> RunResult:
    """Record drive ``index`` of ``config`` into ``out/run_NNN`` (skipped when complete,
    resumed when interrupted), the folder already checked by :func:`prepare_record`.
    ``renderer(rig)``: the renderer to draw with (default: one made here and closed after);
    ``tick()``: called after each rendered stereo pair."""
    from slamsteer.sim.weather import get_weather

    out = Path(out)
    if town is None:
        from slamsteer.sim.town import load_town

        town = load_town(config.town)
    route = town.route()
    rig = make_rig(config)
    show = sys.stderr.isatty() if progress is None else progress
    weather = get_weather(config.weather)
    name = f"{RUN_PREFIX}{index:03d}"
    run_dir = out / name
    ident = identity(config, index, town)
    plan = plan_run(config, index, town, route, rig)
    meta = _read_meta(run_dir) if run_dir.is_dir() else None
    done = complete_prefix(run_dir, plan.frames) if meta else 0
    if meta and meta.get("complete") is True and done == plan.frames:
        return RunResult(run_dir, "skipped", plan.frames, 0, 0.0, folder_bytes(run_dir))
    # Batches start at multiples of ``batch`` so a resumed run draws every frame in the
    # same batch as an uninterrupted one (the renderer's pixels depend, by a grey level
    # or two, on a tile's place in its batch).
    done -= done % config.batch
    status = "resumed" if meta and done > 0 else "recorded"
    _remove_temp_files(run_dir)
    _write_run_files(run_dir, config, plan, town, route, rig, ident)
    own: RendererLike | None = None
    if renderer is None and done < plan.frames:
        own = default_renderer(town, rig.width, rig.height, rig.K)
    t0 = time.perf_counter()
    writer = FrameWriter(config.workers, config.png_compression)
    ok = False
    try:
        from tqdm import tqdm

        draw = own if own is not None else renderer(rig) if done < plan.frames else None
        bar = tqdm(
            total=plan.frames,
            initial=done,
            desc=name,
            unit="frame",
            disable=not show,
            leave=True,
            dynamic_ncols=True,
        )
        for k0 in range(done, plan.frames, config.batch):
            ks = list(range(k0, min(k0 + config.batch, plan.frames)))
            poses = np.empty((2 * len(ks), 4, 4))
            poses[0::2] = plan.world_from_left[ks]
            poses[1::2] = plan.world_from_right[ks]
            frames = np.repeat(ks, 2)
            eyes = np.tile([0, 1], len(ks))
            result = draw.render(
                poses,
                weather,
                seed=plan.seed,
                frame=frames,
                K=rig.K,
                width=rig.width,
                height=rig.height,
                eye=eyes,
            )
            for i, k in enumerate(ks):
                writer.submit(run_dir / "image_2" / frame_name(k), result.rgb[2 * i])
                writer.submit(run_dir / "image_3" / frame_name(k), result.rgb[2 * i + 1])
                if tick is not None:
                    tick()
            bar.update(len(ks))
        bar.close()
        writer.drain()
        ok = True
    finally:
        writer.close(failed=not ok)
        if own is not None:
            own.close()
    seconds = time.perf_counter() - t0
    write_json(
        run_dir / "meta.json",
        _meta(
            config,
            plan,
            town,
            route,
            rig,
            ident,
            True,
            {
                "record_seconds": round(seconds, 3),
                "record_fps": round((plan.frames - done) / seconds, 3) if seconds > 0 else None,
            },
        ),
    )
    return RunResult(
        run_dir, status, plan.frames, plan.frames - done, seconds, folder_bytes(run_dir)
    )
