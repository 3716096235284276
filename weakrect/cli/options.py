"""Command-line options derived from the config dataclasses: one flag per field, named after it.

``config_options(PreprocessConfig)`` adds ``--every``, ``--max-error-px``, ... (a bool field becomes
``--name/--no-name``), each with the field's help text, type and choices, grouped in ``--help`` by
section, plus ``--preset``, ``--config FILE`` and repeatable ``--set section.key=value``. Flags
default to "not given", so that the values resolve in one order: field defaults, preset, config
file, ``--set``, flags.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import click

from ..config import base_type, field_types, load_config_file, parse_overrides, section_fields

_SEP = "__"  # click parameter name: <section>__<field>


def flag_name(field_name: str) -> str:
    return "--" + field_name.replace("_", "-")


class GroupedCommand(click.Command):
    """A command whose ``--help`` lists options under headings, in the order the headings first
    appear: a derived option's section, or ``groups[param name]`` for the command's own options."""

    def __init__(self, *args: Any, groups: dict[str, str] | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.groups = groups or {}

    def format_options(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        sections: dict[str, list[tuple[str, str]]] = {}
        for param in self.get_params(ctx):
            record = param.get_help_record(ctx) if isinstance(param, click.Option) else None
            if record is not None:
                title = getattr(param, "group", None) or self.groups.get(param.name or "", "Other options")
                sections.setdefault(title, []).append(record)
        for title, records in sections.items():
            with formatter.section(title):
                formatter.write_dl(records)


def _option(section: str, f: dataclasses.Field, annotation: Any, default: Any, group: str) -> click.Option:
    kind, _ = base_type(annotation)
    help_text = f.metadata.get("help", "")
    shown = "none" if default is None else str(default).lower() if isinstance(default, bool) else default
    help_text = f"{help_text}  [{section}.{f.name}; default: {shown}]"
    name = flag_name(f.name)
    if kind is bool:
        option = click.Option(
            [f"{name}/--no-{f.name.replace('_', '-')}", f"{section}{_SEP}{f.name}"], default=None, help=help_text
        )
    else:
        choices = f.metadata.get("choices")
        ptype = click.Choice(list(choices)) if choices else {int: click.INT, float: click.FLOAT}.get(kind, click.STRING)
        option = click.Option(
            [name, f"{section}{_SEP}{f.name}"],
            type=ptype,
            default=None,
            help=help_text,
            metavar=f.metadata.get("metavar"),
        )
    option.group = group  # type: ignore[attr-defined]
    return option


def config_options(
    root_cls: type,
    presets: list[str] | None = None,
    default_preset: str | None = None,
    titles: dict[str, str] | None = None,
    preset_help: str = "Named settings shipped with weakrect.",
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """A decorator adding every CLI field of ``root_cls``'s sections as an option, and the
    ``--preset`` / ``--config`` / ``--set`` options."""
    titles = titles or {}

    def decorate(command: Callable[..., Any]) -> Callable[..., Any]:
        params: list[click.Parameter] = []
        seen: dict[str, str] = {}
        example = None  # --set's example: the first number setting of these sections, at its default
        for section, cls in section_fields(root_cls).items():
            defaults = cls()
            types = field_types(cls)
            for f in dataclasses.fields(cls):
                if not f.metadata.get("cli", True):
                    continue
                if f.name in seen:  # a flag is a field's name, so names must be unique across sections
                    raise TypeError(f"{root_cls.__name__}: {f.name} is in [{seen[f.name]}] and [{section}]")
                seen[f.name] = section
                group = titles.get(f.metadata.get("group") or section, (f.metadata.get("group") or section).title())
                params.append(_option(section, f, types[f.name], getattr(defaults, f.name), group))
                value = getattr(defaults, f.name)
                if example is None and isinstance(value, int | float) and not isinstance(value, bool):
                    example = f"{section}.{f.name}={value}"
        config_group = "Configuration"
        if presets:
            opt = click.Option(
                ["--preset"],
                type=click.Choice(presets),
                default=default_preset,
                help=preset_help,
                show_default=True,
            )
            opt.group = config_group  # type: ignore[attr-defined]
            params.append(opt)
        for opt in (
            click.Option(
                ["--config", "config_file"],
                type=click.Path(dir_okay=False),
                default=None,
                help="Settings from a TOML file ([section] key = value), or the config of a dataset's "
                "manifest.json / a run's config.json.",
            ),
            click.Option(
                ["--set", "set_values"],
                multiple=True,
                metavar="SECTION.KEY=VALUE",
                help="Override one setting (repeatable)" + (f", e.g. --set {example}." if example else "."),
            ),
        ):
            opt.group = config_group  # type: ignore[attr-defined]
            params.append(opt)
        for param in reversed(params):  # as click's own decorators do: the command reverses them
            click.decorators._param_memo(command, param)
        return command

    return decorate


def pop_config_layers(kwargs: dict[str, Any], root_cls: type) -> tuple[str | None, list[dict[str, Any]]]:
    """Take the derived options out of a command's ``kwargs``: ``(preset, [config file, --set, flags])``,
    each a dict of sections, ready for ``weakrect.config.resolve``."""
    flags: dict[str, dict[str, Any]] = {}
    for key in [k for k in kwargs if _SEP in k]:
        value = kwargs.pop(key)
        section, name = key.split(_SEP, 1)
        if value is not None:
            flags.setdefault(section, {})[name] = value
    config_file = kwargs.pop("config_file", None)
    file_layer = load_config_file(config_file) if config_file else {}
    set_layer = parse_overrides(kwargs.pop("set_values", ()) or (), root_cls)
    return kwargs.pop("preset", None), [file_layer, set_layer, flags]
