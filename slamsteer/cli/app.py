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


def ray_option(work: str):
    """The ``--ray ADDRESS`` option of the commands whose per-run work can run as Ray tasks
    (:func:`slamsteer.fleet.make_executor`); ``work`` says what each task does."""
    return typer.Option(
        None,
        "--ray",
        metavar="ADDRESS",
        help=f"{work} as a Ray task: a cluster's HOST:PORT, 'auto' (this machine's cluster) or "
        "'local[:CPUS]' (start one here). Default: this process.",
    )
