"""The ``mocap-fit`` command line: a thin shell over the Python API.

Exit codes: 0 success, 1 warnings under ``--strict`` (or a failed trial in a batch), 2 bad input.
Bad input prints one line on stderr (file and problem) and no traceback unless ``--debug``.
"""

from __future__ import annotations

import json
import sys
import traceback
from collections.abc import Callable
from functools import wraps

import click

from mocap_fit.errors import InputError, MocapFitError

EXIT_INPUT = 2


def _guard(func: Callable) -> Callable:
    """Turn our errors into one line and exit code 2 (traceback only with --debug)."""

    @wraps(func)
    def wrapper(*args, **kwargs):
        debug = kwargs.get("debug", False) or click.get_current_context().find_root().params.get(
            "debug", False)
        try:
            return func(*args, **kwargs)
        except (MocapFitError, OSError) as exc:
            if debug:
                traceback.print_exc()
            msg = str(exc) if isinstance(exc, MocapFitError) else f"error: {exc}"
            click.echo(f"mocap-fit: {msg}", err=True)
            sys.exit(EXIT_INPUT)

    return wrapper


class DefaultToFit(click.Group):
    """``mocap-fit TRIAL ...`` means ``mocap-fit fit TRIAL ...``."""

    def parse_args(self, ctx, args):
        if args and args[0] not in self.commands and not args[0].startswith("-"):
            args = ["fit", *args]
        return super().parse_args(ctx, args)


@click.group(cls=DefaultToFit, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--debug", is_flag=True, help="Show tracebacks.")
@click.version_option(package_name="mocap-fit")
def main(debug: bool) -> None:
    """Physically consistent multibody kinematics from motion-capture markers.

    `mocap-fit TRIAL` is the same as `mocap-fit fit TRIAL`.
    """


@main.command()
@click.argument("files", nargs=-1, required=True, type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@click.option("--vertical", type=click.Choice(["auto", "z", "y"]), default="auto",
              show_default=True, help="The file's vertical axis.")
@click.option("--debug", is_flag=True, help="Show tracebacks.")
@_guard
def inspect(files, as_json, vertical, debug):
    """Describe trial FILES: rate, frames, markers and gaps, analog, plates, subject."""
    from mocap_fit.inspect import format_text, summarize
    from mocap_fit.io import load_trial

    infos = []
    failed = None
    for f in files:
        try:
            infos.append(summarize(load_trial(f, vertical=vertical)))
        except InputError as exc:
            if len(files) == 1:
                raise
            click.echo(f"mocap-fit: {exc}", err=True)
            failed = exc
    if as_json:
        payload = infos[0] if len(files) == 1 else infos
        click.echo(json.dumps(payload, indent=2, default=float))
    else:
        click.echo("\n\n".join(format_text(i) for i in infos))
    if failed is not None:
        sys.exit(EXIT_INPUT)


if __name__ == "__main__":  # pragma: no cover
    main()
