"""``slamsteer`` command line. Each stage's commands live in their own module; heavy imports
happen inside the commands so ``slamsteer --help`` is fast."""

from __future__ import annotations

import sys

from slamsteer.cli.app import app
from slamsteer.errors import UserError

# Command modules register their commands on ``app`` when imported, in the order of ``--help``.
# isort: off
from slamsteer.cli import sim as _sim  # noqa: F401,E402
from slamsteer.cli import render as _render  # noqa: F401,E402
from slamsteer.cli import mapping as _mapping  # noqa: F401,E402
from slamsteer.cli import metrics as _metrics  # noqa: F401,E402
from slamsteer.cli import labels as _labels  # noqa: F401,E402
from slamsteer.cli import learn as _learn  # noqa: F401,E402
from slamsteer.cli import demo as _demo  # noqa: F401,E402
from slamsteer.cli import drive as _drive  # noqa: F401,E402
# isort: on


def main() -> None:
    """Entry point: user errors are one line on stderr and exit code 1, never a traceback."""
    try:
        app()
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
