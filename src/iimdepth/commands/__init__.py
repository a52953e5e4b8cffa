"""One module per sub-command; each defines ``command`` (a click.Command). Keep heavy imports inside
the command function so that `iimdepth --help` starts fast."""

import click


class OutFolder(click.Path):
    """``--out``: a path that is not empty (``--out ''`` from an unset shell variable would write into the
    current folder)."""

    name = "folder"

    def convert(self, value, param, ctx):
        if isinstance(value, str) and not value.strip():
            self.fail("an empty path; name the output folder", param, ctx)
        return super().convert(value, param, ctx)
