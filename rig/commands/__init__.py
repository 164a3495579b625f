"""Subcommands of the rig command line; each module registers one or more."""
