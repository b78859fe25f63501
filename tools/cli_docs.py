"""Write the CLI reference (docs/cli.md) from the click commands themselves, so it cannot drift.

    python tools/cli_docs.py > docs/cli.md          regenerate it
    python tools/cli_docs.py --check docs/cli.md    exit 1 with one line if the file is stale
"""

from __future__ import annotations

import inspect
import sys
from pathlib import Path

import click

HEADER = """# Command-line reference

Generated from the `tether` command's own definitions by `tools/cli_docs.py`; do not edit by hand.
Regenerate with `python tools/cli_docs.py > docs/cli.md` (a test fails when this file is stale).
Every error a person can fix (a missing file, a malformed dataset, an unknown algorithm or option)
is one line on stderr starting `tether: error:` and exit code 2.
"""

# A fixed width: click otherwise wraps to the terminal, and the file must not depend on it.
WIDTH = 100


def _commands(group: click.Command, ctx: click.Context):
    """(path, command, context) for the group and every command below it, depth first, by name."""
    yield ctx.command_path, group, ctx
    if isinstance(group, click.Group):
        for name in sorted(group.list_commands(ctx)):
            sub = group.get_command(ctx, name)
            if sub is None or sub.hidden:
                continue
            sub_ctx = click.Context(sub, info_name=name, parent=ctx, terminal_width=WIDTH,
                                    max_content_width=WIDTH)
            yield from _commands(sub, sub_ctx)


def _section(path: str, command: click.Command, ctx: click.Context) -> str:
    lines = [f"## `{path}`", ""]
    if command.help:
        lines += [inspect.cleandoc(click.unstyle(command.help)), ""]
    pieces = command.collect_usage_pieces(ctx)
    lines += ["```", f"{path} {' '.join(pieces)}".rstrip(), "```", ""]
    if isinstance(command, click.Group):
        subs = [(n, command.get_command(ctx, n)) for n in sorted(command.list_commands(ctx))]
        lines += ["Commands:", ""]
        lines += [f"- `{n}`: {c.get_short_help_str(limit=200)}" for n, c in subs if c and not c.hidden]
        lines.append("")
    options = []
    for param in command.get_params(ctx):
        if isinstance(param, click.Argument):  # named in the usage line
            continue
        record = param.get_help_record(ctx)
        if record is None:
            continue
        names, text = record
        options.append(f"- `{names}`" + (f": {' '.join(text.split())}" if text else ""))
    if options:
        lines += ["Options:", "", *options, ""]
    return "\n".join(lines)


def render() -> str:
    """The whole reference as markdown."""
    from tether.cli import cli

    root = click.Context(cli, info_name="tether", terminal_width=WIDTH, max_content_width=WIDTH,
                         **cli.context_settings)
    body = [_section(path, cmd, ctx) for path, cmd, ctx in _commands(cli, root)]
    return HEADER + "\n" + "\n".join(body)


def main(argv: list[str]) -> int:
    if argv[:1] == ["--check"] and len(argv) == 2:
        path = Path(argv[1])
        current = path.read_text(encoding="utf-8") if path.is_file() else None
        if current != render():
            print(f"{path} is stale: regenerate it with `python tools/cli_docs.py > {path}`",
                  file=sys.stderr)
            return 1
        return 0
    if argv:
        print("usage: python tools/cli_docs.py [--check FILE]", file=sys.stderr)
        return 2
    sys.stdout.write(render())
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
