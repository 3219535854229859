"""The town file format (``maps/*.yaml``): a pydantic schema and a loader that turns every
problem into a one-line :class:`~slamsteer.errors.UserError` naming the file and the key.

The format is documented for users in ``maps/README.md``. Units are metres, world frame z up.
"""

from __future__ import annotations

import os
from pathlib import Path

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from slamsteer.errors import UserError


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", populate_by_name=True)


class RoadSpec(_Strict):
    """One two-lane road between two nodes (centreline from ``from`` to ``to``).

    ``bulge``: sagitta of a circular arc in metres, positive bulging to the LEFT of the
    ``from -> to`` direction (0 = straight). ``via``: a point [x, y] the arc passes through
    (alternative to ``bulge``).
    """

    id: str | None = None
    from_: str = Field(alias="from")
    to: str
    bulge: float = 0.0
    via: tuple[float, float] | None = None

    @model_validator(mode="after")
    def _one_shape(self) -> RoadSpec:
        if self.bulge != 0.0 and self.via is not None:
            raise ValueError("give either bulge or via, not both")
        return self


class BuildingSpec(_Strict):
    """Buildings set back behind the sidewalks, placed in slots along every road side."""

    styles: list[int] = Field(default_factory=lambda: [0, 1, 2, 3, 4, 5, 6, 7])
    frontage: tuple[float, float] = (8.0, 20.0)
    depth: tuple[float, float] = (8.0, 16.0)
    height: tuple[float, float] = (6.0, 24.0)
    gap: tuple[float, float] = (1.0, 6.0)
    setback: tuple[float, float] = (1.5, 4.0)
    probability: float = Field(0.85, ge=0.0, le=1.0)


class TreeSpec(_Strict):
    """Street trees on the sidewalks (every ``spacing`` m, jittered) and trees in open grass."""

    spacing: float = Field(14.0, gt=1.0)
    jitter: float = Field(2.0, ge=0.0)
    probability: float = Field(0.8, ge=0.0, le=1.0)
    park_count: int = Field(40, ge=0)
    conifer_share: float = Field(0.3, ge=0.0, le=1.0)


class PoleSpec(_Strict):
    """Street lights on the sidewalks, alternating sides every ``spacing`` m."""

    spacing: float = Field(35.0, gt=2.0)
    height: float = Field(6.5, gt=1.0)


class SignSpec(_Strict):
    """Signs on the right sidewalk before each intersection entry (plate ``styles`` chosen at
    random)."""

    enabled: bool = True
    styles: list[int] = Field(default_factory=lambda: [1, 2, 3, 4])
    probability: float = Field(1.0, ge=0.0, le=1.0)


class TownSpec(_Strict):
    """A whole town file. See ``maps/README.md``."""

    name: str
    seed: int = 0
    lane_width: float = Field(3.5, gt=2.0, le=6.0)
    curb_width: float = Field(0.3, gt=0.0, le=2.0)
    curb_height: float = Field(0.15, gt=0.0, le=0.5)
    sidewalk_width: float = Field(3.0, gt=0.5, le=15.0)
    corner_radius: float = Field(14.0, gt=0.0)
    intersection_size: float = Field(10.0, gt=0.0)
    ground_resolution: float = Field(0.1, ge=0.02, le=0.5)
    margin: float = Field(30.0, ge=0.0)
    dash_length: float = Field(3.0, gt=0.0)
    dash_gap: float = Field(6.0, gt=0.0)
    line_width: float = Field(0.15, gt=0.0, le=0.5)
    nodes: dict[str, tuple[float, float]]
    roads: list[RoadSpec] = Field(min_length=1)
    route: list[str] = Field(min_length=2)
    buildings: BuildingSpec = Field(default_factory=BuildingSpec)
    trees: TreeSpec = Field(default_factory=TreeSpec)
    poles: PoleSpec = Field(default_factory=PoleSpec)
    signs: SignSpec = Field(default_factory=SignSpec)

    @property
    def road_half_width(self) -> float:
        """Half width of the roadway (two lanes), m."""
        return self.lane_width

    @property
    def sidewalk_outer(self) -> float:
        """Lateral distance of the sidewalk's outer edge from the road centreline, m."""
        return self.lane_width + self.curb_width + self.sidewalk_width


def _key(loc: tuple) -> str:
    return ".".join(str(p) for p in loc) or "(root)"


def parse_town(data: object, source: str) -> TownSpec:
    """Validate a parsed YAML document; every problem is a UserError ``"<source>: key <k>:
    ..."``."""
    if not isinstance(data, dict):
        raise UserError(
            f"{source}: a town file must be a mapping of keys (name, nodes, roads, route)"
        )
    try:
        spec = TownSpec.model_validate(data)
    except ValidationError as exc:
        errors = exc.errors()
        # a misspelt key shows up as "extra" plus "missing": name the misspelt one
        err = next((e for e in errors if e["type"] == "extra_forbidden"), errors[0])
        more = (
            f" (and {len(errors) - 1} more problem{'s' if len(errors) > 2 else ''})"
            if len(errors) > 1
            else ""
        )
        raise UserError(f"{source}: key {_key(err['loc'])}: {err['msg']}{more}") from None
    if len(spec.nodes) < 2:
        raise UserError(f"{source}: key nodes: a town needs at least two nodes")
    seen_ids: set[str] = set()
    pairs: set[frozenset[str]] = set()
    for i, road in enumerate(spec.roads):
        for field, alias in (("from_", "from"), ("to", "to")):
            node = getattr(road, field)
            if node not in spec.nodes:
                raise UserError(f"{source}: key roads.{i}.{alias}: unknown node {node!r}")
        if road.from_ == road.to:
            raise UserError(f"{source}: key roads.{i}.to: a road must join two different nodes")
        pair = frozenset((road.from_, road.to))
        if pair in pairs:
            raise UserError(
                f"{source}: key roads.{i}: a second road between {road.from_!r} and "
                f"{road.to!r} (one road per node pair)"
            )
        pairs.add(pair)
        rid = road.id if road.id is not None else f"r{i}"
        if rid in seen_ids:
            raise UserError(f"{source}: key roads.{i}.id: duplicate road id {rid!r}")
        seen_ids.add(rid)
    for i, node in enumerate(spec.route):
        if node not in spec.nodes:
            raise UserError(f"{source}: key route.{i}: unknown node {node!r}")
    if spec.corner_radius <= spec.sidewalk_outer:
        raise UserError(
            f"{source}: key corner_radius: {spec.corner_radius} m must exceed the "
            f"road's half width with sidewalk ({spec.sidewalk_outer:.2f} m)"
        )
    if spec.intersection_size < spec.lane_width:
        raise UserError(
            f"{source}: key intersection_size: {spec.intersection_size} m must be at "
            f"least lane_width ({spec.lane_width} m)"
        )
    for name in ("frontage", "depth", "height", "gap", "setback"):
        lo, hi = getattr(spec.buildings, name)
        if not 0.0 <= lo <= hi:
            raise UserError(
                f"{source}: key buildings.{name}: need 0 <= min <= max, got [{lo}, {hi}]"
            )
    for key, styles, lo in (
        ("buildings.styles", spec.buildings.styles, 0),
        ("signs.styles", spec.signs.styles, 1),
    ):
        if not styles or any(not lo <= s <= 7 for s in styles):
            raise UserError(f"{source}: key {key}: need a non-empty list of style ids in {lo}..7")
    return spec


def read_town_file(path: str | os.PathLike) -> TownSpec:
    """Read and validate a town YAML file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise UserError(
            f"{path}: cannot read town file ({exc.strerror or exc.__class__.__name__})"
        ) from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise UserError(f"{path}: not valid YAML{where}") from None
    return parse_town(data, str(path))
