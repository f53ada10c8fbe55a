"""Write docs/cli.md from the click commands (whose options are generated from the config fields).

Run: python scripts/gen_cli_doc.py   (a test checks that docs/cli.md is current)
"""

import sys
import textwrap
from pathlib import Path

import click

ROOT = Path(__file__).resolve().parents[1]

HEADER = """# Command line

Generated from the commands themselves by `scripts/gen_cli_doc.py`: every option of a stage comes
from a field of the stage's config (`occgen/core/config.py`), with its help, default and admitted
range, so the CLI and the library cannot drift. A bad value gets the same message from the config
in Python as here, with the field called by its option.

## Conventions

- **Input folders are named after the table they hold:** `--objects`, `--scenes`, `--pairs`,
  `--features` (`embed` and `train` also take `--data` for their pairs folder). Source files
  keep their own names: `--annotations`, `--images`, `--faces`, `--pairs` (eval's pair list).
- **`--out` is always a folder.** The stages write shards there; `train` writes `OUT/apdc.pt` or
  `OUT/mr.pt` and its metrics; `eval` its report files; `preview` `OUT/preview.png`.
- **`--overwrite`** on every command that writes: without it, an output made by a different run
  is refused; with it, only occgen's own files there are replaced. An output folder is never an
  input folder of the same command, nor inside one, nor around one.
- **`--workers` is always processes** (`eval` has `--threads` for its networks' CPU threads).
- **`--mirror`** everywhere a mirrored image is used (embed, both trainings, eval).
- **`--split`** names the objects' split everywhere (`extract`: the split recorded; `compose` and
  `eval`: the split drawn from).
- **`--progress auto|bar|log|none`** comes before the command (`occgen --progress log compose ...`,
  or `OCCGEN_PROGRESS=log`): `auto`, the default, draws a bar on a terminal and writes a plain line
  every 5% or 30 s where there is none (a scheduler, CI, `nohup`); `none` shows nothing.
- Ranges are written `a:b`, counts `N` or `A-B` (`--occluders 1-3`), lists `x,y,z`; name lists are
  files with one name a line.
"""


def _default(param) -> str:
    if param.is_flag and not param.secondary_opts:
        return ""
    default = param.default
    if default is None or callable(default) or type(default).__name__ == "Sentinel" or \
            (isinstance(default, tuple) and not default):
        return ""
    if isinstance(default, bool):
        return f"`{param.opts[0] if default else param.secondary_opts[0]}`"
    return f"`{default}`"


def _command(name: str, cmd: click.Command) -> list[str]:
    ctx = click.Context(cmd, info_name=f"occgen {name}")
    first, _, rest = (cmd.help or "").partition("\n")
    body = textwrap.dedent(rest.replace("\b\n", "")).strip()
    lines = [f"## occgen {name}", "", first.strip(), ""] + ([body, ""] if body else []) + [
             "```", cmd.get_usage(ctx).strip(), "```", ""]
    rows = []
    for p in cmd.get_params(ctx):
        if not isinstance(p, click.Option) or p.hidden or "--help" in p.opts:
            continue
        names = ", ".join(f"`{o}`" for o in p.opts + p.secondary_opts)
        help_text = (p.help or "").replace("|", "\\|")
        if p.required:
            help_text += " **Required.**"
        rows.append(f"| {names} | {_default(p)} | {help_text} |")
    if rows:
        lines += ["| option | default | meaning |", "|---|---|---|"] + rows + [""]
    return lines


def render() -> str:
    sys.path.insert(0, str(ROOT))
    from occgen.cli.main import cli

    lines = [HEADER]
    ctx = click.Context(cli, info_name="occgen")
    for name in cli.list_commands(ctx):
        cmd = cli.get_command(ctx, name)
        if isinstance(cmd, click.Group):
            for sub in cmd.list_commands(ctx):
                lines += _command(f"{name} {sub}", cmd.get_command(ctx, sub))
        else:
            lines += _command(name, cmd)
    return "\n".join(lines).rstrip() + "\n"


if __name__ == "__main__":
    (ROOT / "docs" / "cli.md").write_text(render())
    print("wrote docs/cli.md")
