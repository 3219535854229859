"""The typer application every command module registers on."""

import typer

app = typer.Typer(
    name="slamsteer",
    help="Self-supervised steering from stereo visual odometry: record, map, label, train, drive.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root() -> None:
    """Self-supervised steering from stereo visual odometry: record, map, label, train, drive."""
