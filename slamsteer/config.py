"""Typed, validated stage configs (pydantic), dumped as YAML beside every output."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError

from slamsteer.errors import UserError
from slamsteer.io.atomic import write_text

C = TypeVar("C", bound="StageConfig")


class StageConfig(BaseModel):
    """Base of every stage's config: unknown keys are errors, values are validated on assignment."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)

    def save(self, path: str | os.PathLike) -> Path:
        """Write the config as YAML (to ``path``, or ``path/config.yaml`` for a folder),
        atomically."""
        path = Path(path)
        if path.is_dir() or not path.suffix:
            path = path / "config.yaml"
        write_text(path, self.to_yaml())
        return path

    @classmethod
    def load(cls: type[C], path: str | os.PathLike) -> C:
        """Read and validate a YAML config; a bad file or key is a one-line UserError."""
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except (OSError, yaml.YAMLError) as exc:
            raise UserError(f"{path}: unreadable config ({exc.__class__.__name__})") from None
        return cls.from_dict(data, source=str(path))

    def with_overrides(self: C, items: list[str], source: str = "--set") -> C:
        """A copy with ``KEY=VALUE`` items applied (VALUE read as YAML, so ``null``, ``2.0``,
        ``true`` work); a bad item, key or value is a one-line UserError."""
        updates = {}
        for item in items:
            key, sep, value = item.partition("=")
            if not sep or key not in type(self).model_fields:
                raise UserError(
                    f"{source} {item}: expected KEY=VALUE with KEY a {type(self).__name__} field"
                )
            try:
                updates[key] = yaml.safe_load(value)
            except yaml.YAMLError:
                raise UserError(f"{source} {item}: the value is not YAML") from None
        return type(self).from_dict({**self.model_dump(), **updates}, source=source)

    @classmethod
    def from_dict(cls: type[C], data: dict, source: str = "config") -> C:
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            err = exc.errors()[0]
            key = ".".join(str(p) for p in err["loc"]) or "(root)"
            raise UserError(f"{source}: key {key!r}: {err['msg']}") from None
