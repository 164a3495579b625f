"""The options of a maneuver, shared by ``rig simulate`` and ``rig run``.

:func:`add_maneuver_arguments` adds them to a parser; :func:`controller_spec_from_args`
turns the parsed values into a :class:`rig.control.stack.ControllerSpec`.
The plant-side options (``--ks``, ``--friction``, ``--ideal``, ``--seed``) are
read by :func:`sim_settings_from_args` and :func:`sim_plant_from_args`.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import replace
from typing import TYPE_CHECKING

from rig.errors import RigInputError
from rig.params import Config, PlantParams, load_config

if TYPE_CHECKING:  # the heavy modules (numba kernels) load only when a command runs, not for `rig --help`
    from rig.control.stack import ControllerSpec
    from rig.sim.plant import SimSettings

DEFAULT_REFERENCE_M = 0.1
DEFAULT_DURATION_S = 8.0
DEFAULT_RATE_HZ = 1000.0


def add_maneuver_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the maneuver options (see the ``rig simulate`` synopsis of issue 3)."""
    parser.add_argument("--config", metavar="F", default=None, help="TOML config with [plant] [design] [uncertainty]")
    parser.add_argument(
        "--gain", default="lmi", metavar="lmi|lqr|paper|K1,K2,K3,K4", help="gain for u = -K x (default: lmi)"
    )
    smc = parser.add_mutually_exclusive_group()
    smc.add_argument("--smc", dest="smc", action="store_true", default=True, help="add the SMC term (default)")
    smc.add_argument("--no-smc", dest="smc", action="store_false", help="linear state feedback only")
    parser.add_argument(
        "--xi",
        default="matched",
        metavar="matched|paper|X1,X2,X3,X4",
        help="sliding-surface row: matched to the gain (default), Table 2's, or four numbers",
    )
    parser.add_argument(
        "--smc-band",
        dest="smc_band",
        type=float,
        default=None,
        metavar="M",
        help="switch the SMC term off inside +-M m of the reference (hysteresis: back on beyond 2M; default off)",
    )
    parser.add_argument(
        "--ks", type=float, default=None, metavar="N_PER_M", help="spring constant of the plant, N/m (design: nominal)"
    )
    parser.add_argument(
        "--friction", choices=("on", "off"), default="on", help="Coulomb friction/stiction (default on)"
    )
    parser.add_argument(
        "--ideal",
        action="store_true",
        help="linear plant: no friction, noise, quantisation, delay; the controller sees the true state",
    )
    parser.add_argument(
        "--reference", type=float, default=DEFAULT_REFERENCE_M, metavar="M", help="step reference, m (default 0.1)"
    )
    parser.add_argument(
        "--duration", type=float, default=DEFAULT_DURATION_S, metavar="S", help="maneuver length, s (default 8)"
    )
    parser.add_argument(
        "--rate", type=float, default=DEFAULT_RATE_HZ, metavar="HZ", help="control rate, Hz (default 1000)"
    )
    parser.add_argument(
        "--estimator", choices=("derivative", "kalman"), default="derivative", help="velocity estimator"
    )
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="random seed of the simulated plant")
    parser.add_argument(
        "--out", "--runs", dest="out", default=None, metavar="DIR", help="write the run as an HDF5 file in DIR"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _xi_choice(text: str) -> str | tuple[float, ...]:
    name = text.strip().lower()
    if name in ("matched", "paper"):
        return name
    parts = [p for p in text.replace(",", " ").split() if p]
    if len(parts) != 4:
        raise RigInputError(f"--xi must be matched, paper or 4 numbers X1,X2,X3,X4, got {text!r}")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise RigInputError(f"--xi must be matched, paper or 4 numbers X1,X2,X3,X4, got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise RigInputError(f"--xi entries must be finite, got {text!r}")
    return values


def _gain_choice(text: str) -> str:
    """The gain spec for ``resolve_gain`` (validated there: unknown names, wrong length)."""
    return text.strip()


def controller_spec_from_args(args: argparse.Namespace) -> ControllerSpec:
    """The :class:`ControllerSpec` of the parsed options (``--gain --smc/--no-smc --xi --smc-band --rate``)."""
    from rig.control.stack import ControllerSpec

    rate = float(args.rate)
    if not (math.isfinite(rate) and rate > 0):
        raise RigInputError(f"--rate must be > 0 Hz, got {args.rate}")
    band = getattr(args, "smc_band", None)
    if band is not None and not (math.isfinite(band) and band > 0):
        raise RigInputError(f"--smc-band must be > 0 m, got {band}")
    return ControllerSpec(
        gain=_gain_choice(args.gain),
        smc=bool(args.smc),
        xi=_xi_choice(args.xi),
        smc_band_m=band,
        rate_hz=rate,
        estimator=getattr(args, "estimator", "derivative"),
    )


def config_from_args(args: argparse.Namespace) -> Config:
    """The design configuration (``--config``, default the paper's)."""
    return load_config(getattr(args, "config", None))


def sim_settings_from_args(args: argparse.Namespace) -> SimSettings:
    """The simulator's settings from ``--ideal`` and ``--friction``."""
    from rig.sim.plant import SimSettings

    if getattr(args, "ideal", False):
        return SimSettings.ideal()
    settings = SimSettings()
    if getattr(args, "friction", "on") == "off":
        settings = settings.without_friction()
    return settings


def sim_plant_from_args(args: argparse.Namespace, config: Config) -> PlantParams:
    """The simulated plant: the config's, with ``--ks`` (N/m) if given (the design stays nominal)."""
    ks = getattr(args, "ks", None)
    if ks is None:
        return config.plant
    if not (math.isfinite(ks) and ks > 0):
        raise RigInputError(f"--ks must be > 0 N/m, got {ks}")
    return replace(config.plant, K_s=float(ks))
