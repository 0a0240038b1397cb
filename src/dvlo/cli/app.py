"""The typer application that every subcommand module registers itself on."""

import typer

app = typer.Typer(
    name="dvlo",
    help=(
        "DVLO: deep visual-LiDAR odometry (ECCV 2024) in pure PyTorch.\n\n"
        "Every subcommand reads and writes the KITTI odometry layout. Bad input stops with one line naming the "
        "file and the problem, and exit code 2."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)


def note_cropped_images(sequences, config) -> None:
    """One stderr note for each distinct sequence (KittiOdometrySequence) whose images the model config
    (DVLOConfig) crops (`dvlo.model.inputs.crop_note`); the run goes on."""
    from dvlo.model.inputs import crop_note

    for seq in {seq.dir: seq for seq in sequences}.values():  # a sequence listed twice gets one note
        note = crop_note(seq.image_size, config)
        if note is not None:
            where = seq.dir / "image_2" if (seq.dir / "image_2").is_dir() else seq.dir  # a bag: the recording
            typer.echo(f"note: {where}: {note}", err=True)


def _version(value: bool) -> None:
    if value:
        from dvlo import __version__

        typer.echo(f"dvlo {__version__}")
        raise typer.Exit()


@app.callback()
def root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
) -> None:
    """DVLO: deep visual-LiDAR odometry (ECCV 2024) in pure PyTorch."""
    from dvlo.machine import keep_freed_memory

    # Reuse freed tensor memory instead of faulting it in again every frame (DVLO_KEEP_FREED_MEMORY=0: off).
    keep_freed_memory()
