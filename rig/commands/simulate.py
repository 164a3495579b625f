"""`rig simulate`: placeholder until its issue lands."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the `simulate` subcommand (not yet implemented)."""
    p = sub.add_parser("simulate", help="(not implemented yet)")
    p.set_defaults(func=lambda args: print("rig simulate: not implemented yet") or 2)
