"""`rig serve`: placeholder until its issue lands."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the `serve` subcommand (not yet implemented)."""
    p = sub.add_parser("serve", help="(not implemented yet)")
    p.set_defaults(func=lambda args: print("rig serve: not implemented yet") or 2)
