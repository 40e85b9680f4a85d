"""``ehs-ros repair``: verify a bag, salvage every readable chunk, report exactly what was lost."""

from __future__ import annotations

import argparse

from ..bag import repair as bag_repair

NAME = "repair"
HELP = ("Check a bag (every chunk CRC-checked) and repair it: rewrite damaged or unclosed .mcap "
        "files from every readable chunk, report what was lost, rebuild metadata.yaml. "
        "In place (originals kept as .damaged) or into --output DIR.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    bag_repair.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    return bag_repair.run(args)
