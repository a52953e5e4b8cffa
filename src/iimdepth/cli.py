"""The `iimdepth` command line. Sub-commands live one per module in `iimdepth.commands`.

Each module there exposes ``command`` (a `click.Command`); this file only discovers and registers them,
so adding a sub-command never touches this file. User errors (`InputError`, click usage errors) print
one message and exit with code 2, without a traceback.
"""

from __future__ import annotations

import importlib
import os
import pkgutil
import sys
import warnings

import click

from iimdepth import __version__
from iimdepth.errors import IimdepthError, one_line


class _Group(click.Group):
    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except IimdepthError as exc:
            # one line, whatever the message holds (configparser's and OpenCV's texts span several)
            click.echo(f"iimdepth: error: {one_line(exc)}", err=True)
            ctx.exit(2)
        except KeyboardInterrupt:
            click.echo("iimdepth: interrupted", err=True)
            ctx.exit(130)
        except MemoryError as exc:  # an input too large for this machine, found where it is allocated
            click.echo(f"iimdepth: error: out of memory ({one_line(exc) or 'MemoryError'}): the input is too large "
                       f"for this machine; crop or bin it, or use a machine with more memory", err=True)
            ctx.exit(1)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="iimdepth")
def cli() -> None:
    """Depth from integral-imaging microscope captures and light-field view grids."""


def _register_commands() -> None:
    import iimdepth.commands as pkg

    for info in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"iimdepth.commands.{info.name}")
        cli.add_command(module.command)


_register_commands()


def _show_warning(message, category, filename, lineno, file=None, line=None, _default=warnings.showwarning):
    """iimdepth's own warnings (about the user's data) as one line, ``iimdepth: warning: ...``, without the
    source file and line that Python's default format prints; other warnings as Python prints them."""
    if category.__module__.split(".")[0] == "iimdepth":
        click.echo(f"iimdepth: warning: {message}", err=True)
    else:
        _default(message, category, filename, lineno, file, line)


def main(argv: list[str] | None = None) -> None:
    # File names need not be valid UTF-8 on Linux (Python keeps their bytes as surrogates): print them
    # escaped instead of failing on the message that names them.
    for stream in (sys.stdout, sys.stderr):
        if hasattr(stream, "reconfigure"):
            stream.reconfigure(errors="backslashreplace")
    warnings.showwarning = _show_warning
    # OpenCV logs its decoders' complaints about a corrupt image on stderr ("[ERROR:1@0.1] grfmt_png.cpp
    # ..."), beside the one-line error that names the file: silence it unless the user asked for it
    os.environ.setdefault("OPENCV_LOG_LEVEL", "SILENT")
    # tifffile logs what it recovers from in a damaged file ("<TiffTag.fromfile> raised TiffFileError...")
    # beside our message about the same file: the command line keeps its own one line
    import logging

    logging.getLogger("tifffile").setLevel(logging.CRITICAL)
    try:
        cli.main(args=argv, prog_name="iimdepth")
    except SystemExit as exc:
        if exc.code == 130:  # Ctrl-C, after the command has cleaned up (outputs are atomic, claims released):
            # leave without the interpreter's teardown, in which torch's worker threads of an interrupted
            # tiled inference aborted the process ("terminate called without an active exception", 134)
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(130)
        raise


if __name__ == "__main__":  # pragma: no cover
    main(sys.argv[1:])
