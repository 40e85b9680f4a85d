"""``ehs-ros repair``: verify a bag, salvage every readable chunk, report exactly what was lost."""

from __future__ import annotations

import argparse

from .. import preflight
from ..bag import repair as bag_repair
from ..errors import RunError

NAME = "repair"
HELP = "check a bag chunk by chunk and repair what is damaged"
DESCRIPTION = ("Check a bag (every chunk CRC-checked) and repair it: rewrite damaged or unclosed .mcap files "
               "from every readable chunk, report what was lost, rebuild metadata.yaml. In place (originals kept "
               "as .damaged) or into --output DIR.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    bag_repair.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    if args.output is not None and not args.check:
        # where --output DIR goes must be writable before anything is read (DIR itself: new or empty)
        preflight.output_dir(args.output.resolve().parent, "--output", shown=args.output)
    try:
        return bag_repair.run(args)
    except OSError as exc:          # a failure the repair does not report itself (e.g. --output vanished)
        raise RunError(f"{exc.strerror or exc}{f': {exc.filename}' if exc.filename else ''}") from None
