"""`rig run`: placeholder until its issue lands."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the `run` subcommand (not yet implemented)."""
    p = sub.add_parser("run", help="(not implemented yet)")
    p.set_defaults(func=lambda args: print("rig run: not implemented yet") or 2)
