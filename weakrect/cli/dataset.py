"""Commands on finished datasets and runs: `inspect`, `export`, `config`."""

from __future__ import annotations

import json
import time
from pathlib import Path

import click

from ..config import to_toml
from ..dataset.export import FORMATS, export
from ..dataset.manifest import MANIFEST, load_manifest, not_a_dataset
from ..dataset.verify import contact_sheet, verify
from ..errors import DatasetError, InputError
from ..io import atomic
from . import ui
from .app import main
from .preprocess import print_summary

_DIR = click.Path(exists=True, file_okay=False, dir_okay=True)


def check_datasets(datasets: tuple[str, ...]) -> None:
    """A folder without a manifest is not a dataset at all: bad input (exit 2), said before torch loads.
    A dataset whose manifest is damaged is the library's DatasetError (exit 1)."""
    for dataset in datasets:
        if not (Path(dataset) / MANIFEST).is_file():
            raise InputError(not_a_dataset(dataset))


@main.command("inspect")
@click.argument("dataset", type=click.Path(path_type=str))
@click.option(
    "--sheet",
    type=click.Path(path_type=str, dir_okay=False),
    help="Also draw a contact sheet of sample pairs to this PNG (or .jpg).",
)
@click.option(
    "--pairs", "num_pairs", type=click.IntRange(min=1), default=8, show_default=True, help="Pairs on the contact sheet."
)
def inspect_command(dataset: str, sheet: str | None, num_pairs: int) -> None:
    """Print DATASET's summary and verify it: every shard opens, every pair is complete, counts match."""
    check_datasets((dataset,))
    with ui.ProgressDisplay(unit="pairs") as display:
        task = display.add_task(f"verifying {dataset}", total=None)
        report = verify(dataset, progress=lambda done, total: display.update(task, completed=done, total=total or None))
    print_summary(report["manifest"])
    if report["problems"]:
        for problem in report["problems"]:
            ui.echo(f"problem: {problem}", err=True, style="red")
        raise DatasetError(f"{dataset}: {len(report['problems'])} problem(s) found; {report['pairs']} readable pairs")
    unchecked = report["pairs"] - report["checksummed_pairs"]
    ui.echo(
        f"verified: {report['pairs']} pairs in {len(report['manifest']['shards'])} shard(s), all complete"
        + (", every byte matching its checksum" if not unchecked else ""),
        style="bold green",
    )
    if unchecked:
        ui.echo(
            f"{unchecked} pair(s) were written without checksums (before weakrect stored them): a damaged byte "
            "in their images or arrays can read as data; preprocess them again to have them checked"
        )
    if sheet:
        with ui.status(f"drawing a contact sheet of {num_pairs} pairs"):
            n = contact_sheet(dataset, sheet, num_pairs)
        ui.echo(f"contact sheet of {n} pairs: {sheet}")


@main.command("export")
@click.argument("dataset", type=_DIR)
@click.argument("directory", type=click.Path(file_okay=False))
@click.option(
    "--format", "format_", type=click.Choice(FORMATS), default="sc-depth", show_default=True, help="Target layout."
)
@click.option(
    "--val-fraction",
    type=click.FloatRange(0.0, 1.0, max_open=True),
    default=0.0,
    show_default=True,
    help="Share of sequences whose pair folders val.txt lists (at least one when > 0 and the dataset has two or "
    "more sequences; a dataset of one sequence gets an empty val.txt, with a warning). The authors' train.py "
    "reads val.txt with its validation loaders, which need depth/ ground truth or sequence folders, not pair "
    "folders: leave it empty (0) and list your own validation folders there.",
)
@click.option("--jpeg-quality", type=click.IntRange(0, 100), default=95, show_default=True)
@click.option(
    "--overwrite",
    is_flag=True,
    help="Replace DIRECTORY when it holds an earlier export (no other folder is replaced); the old one "
    "stays until the new one is complete.",
)
def export_command(
    dataset: str, directory: str, format_: str, val_fraction: float, jpeg_quality: int, overwrite: bool
) -> None:
    """Write DATASET to DIRECTORY in another trainer's layout (sc-depth: SC-SfMLearner's pair folders)."""
    check_datasets((dataset,))
    t0 = time.monotonic()
    with ui.ProgressDisplay(unit="pairs") as display:
        task = display.add_task(f"exporting to {directory} ({format_})", total=None)
        summary = export(
            dataset,
            directory,
            format_,
            val_fraction=val_fraction,
            jpeg_quality=jpeg_quality,
            progress=lambda done, total: display.update(task, completed=done, total=total or None),
            overwrite=overwrite,
        )
    elapsed = time.monotonic() - t0
    t = ui.table(["sequence", "folder", "pairs", "split"])
    t.columns[1].justify = t.columns[3].justify = "left"
    split = {"train": 0, "val": 0}
    for s in summary["sequences"]:
        split[s["split"]] += 1
        ui.add_row(t, [s["sequence"], s["folder"], s["num_pairs"], s["split"]])
    ui.print_table(t)
    rate = summary["num_pairs"] / elapsed if elapsed > 0 else 0.0
    ui.echo(
        f"exported {summary['num_pairs']} pairs of {len(summary['sequences'])} sequences to {directory} "
        f"({split['train']} train, {split['val']} val) in {elapsed:.1f} s, {rate:.1f} pairs/s",
        style="bold green",
    )
    if val_fraction > 0 and not split["val"]:
        ui.echo(
            f"warning: val.txt is empty: --val-fraction holds out whole sequences, and {dataset} has only one",
            err=True,
            style="yellow",
        )


@main.command("config")
@click.argument("source", type=click.Path(exists=True, path_type=str))
@click.option(
    "--out",
    type=click.Path(dir_okay=False, path_type=str),
    default=None,
    help="Write the TOML to this file instead of printing it.",
)
def config_command(source: str, out: str | None) -> None:
    """The settings a dataset or a training run was made with, as TOML for --config.

    SOURCE is a dataset folder (its manifest.json), a training run folder (its config.json), or either
    file. `weakrect preprocess ... --config FILE` with the result reproduces the dataset: the same
    fingerprint, every shard reused.
    """
    path = Path(source)
    if path.is_dir():
        path = path / MANIFEST if (path / MANIFEST).is_file() else path / "config.json"
    if path.name == MANIFEST:
        data = load_manifest(path.parent)
        header = f"settings of the weakrect dataset {path.parent} (preset {data.get('options', {}).get('preset')})"
    else:
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise InputError(f"{path} is neither a dataset's manifest nor a run's config.json: {exc}") from exc
        header = f"settings of the weakrect training run {path.parent}"
    sections = data.get("config") if isinstance(data, dict) else None
    if not isinstance(sections, dict):
        raise InputError(f"{path} holds no settings ('config')")
    text = to_toml({k: v for k, v in sections.items() if isinstance(v, dict)}, header)
    if out is None:
        click.echo(text, nl=False)
    else:
        atomic.write_text(out, text)
        click.echo(f"wrote {out}")
