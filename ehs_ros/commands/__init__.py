"""Subcommands of ``ehs-ros`` (one module each; see ehs_ros/cli.py)."""
