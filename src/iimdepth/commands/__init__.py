"""One module per sub-command; each defines ``command`` (a click.Command). Keep heavy imports inside
the command function so that `iimdepth --help` starts fast."""

import click

#: ``--pattern`` of the commands that read a folder of views (`iimdepth.io.views`).
VIEW_PATTERN_HELP = ("View file pattern of a folder of views not in HCI or NAME_RR_CC.png naming, e.g. "
                     "'img-{v}-{u}.png' ({v} row, {u} column, * any text).")


#: ``--quiet`` of every command with progress bars (bars also hide by themselves where stderr is no terminal).
quiet_option = click.option("--quiet", is_flag=True, help="No progress bars.")


class OutFolder(click.Path):
    """``--out``: a path that is not empty (``--out ''`` from an unset shell variable would write into the
    current folder)."""

    name = "folder"

    def convert(self, value, param, ctx):
        if isinstance(value, str) and not value.strip():
            self.fail("an empty path; name the output folder", param, ctx)
        return super().convert(value, param, ctx)


def parse_option_value(text: str):
    """A method option's VALUE as typed on the command line: a TOML value (number, [list], "string",
    true/false; also True/False, as Python writes them), else the bare text as a string."""
    import tomllib

    text = text.strip()
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text
