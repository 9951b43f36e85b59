"""Argument types and output helpers shared by the commands (stdlib only at import time)."""

from __future__ import annotations

import argparse
import json
import math
import sys

from canloop.argtypes import nonnegative_int, positive_int  # noqa: F401 - the commands' counts, from here as before


def positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number > 0")
    return v


def finite_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number")
    return v


def nonnegative_float(text: str) -> float:
    v = finite_float(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return v


def probability(text: str) -> float:
    v = finite_float(text)
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a probability in [0, 1]")
    return v


def model_number(text: str) -> int:
    if text not in ("1", "2"):
        raise argparse.ArgumentTypeError(f"{text!r}: the model is 1 (eq. 20) or 2 (eq. 21)")
    return int(text)


def add_experiment_arguments(p: argparse.ArgumentParser, duration: bool = True) -> None:
    """The experiment's own options, the same in ``canloop sim``, ``canloop run`` and ``canloop faults`` (the fields
    of :class:`canloop.config.experiment.ExperimentConfig` they give: model, delay, seed, and duration_s unless the
    command fixes it)."""
    p.add_argument("--model", type=model_number, default=2, help="1: eq. 20 regressor, 2: eq. 21 (default 2)")
    p.add_argument("--delay", default="rd100", help="ref, rd75, rd100, norm, gam, invgam, const:S, file:PATH[#COL] "
                   "(default rd100)")
    p.add_argument("--seed", type=nonnegative_int, default=0,
                   help="seed of the delay sequence and of the injected noise and frame loss (default 0)")
    if duration:
        p.add_argument("--duration", type=positive_float, default=None,
                       help="experiment seconds (default: the loop's; 40 for the paper's)")
    add_loop_argument(p)


def add_loop_argument(p: argparse.ArgumentParser) -> None:
    """--loop FILE.toml: the loop (plant of any order, h, design, identification, reference, ISE window, duration;
    :mod:`canloop.config.loop`)."""
    p.add_argument("--loop", metavar="FILE.toml", default=None,
                   help="the loop file: plant, h, design, identification, reference, ISE window, duration "
                        "(default: the paper's loop, loops/paper.toml)")


def loop_experiment_fields(args) -> dict:
    """The ExperimentConfig's ``loop`` of ``--loop`` (the paper's loop without it), with the options that override
    the loop's own values where given: --duration, --ise, --reference, --u-limit."""
    from dataclasses import replace

    from canloop.config.loop import paper_loop, read_loop

    path = getattr(args, "loop", None)
    loop = read_loop(path) if path else paper_loop()
    fields = {}
    if getattr(args, "duration", None) is not None:
        fields["duration_s"] = args.duration
    if getattr(args, "ise", None) is not None:
        fields["ise_definition"] = args.ise
    if getattr(args, "reference", None) is not None:
        from canloop.config.experiment import Reference

        given = Reference.parse(args.reference)  # kind and amplitude; the edges are the loop's
        fields["reference"] = replace(loop.reference, kind=given.kind, amplitude=given.amplitude)
    if getattr(args, "u_limit", None) is not None:
        fields["u_limit"] = args.u_limit
    return {"loop": replace(loop, **fields)}


def add_u_limit_argument(p: argparse.ArgumentParser) -> None:
    """--u-limit: the controller's own clip (ExperimentConfig.u_limit), known to it, unlike --actuator-limit."""
    p.add_argument("--u-limit", type=positive_float, metavar="U",
                   help="clip |u| to U in the controller, with anti-windup (default: no limit, as in the paper)")


def add_reading_arguments(p: argparse.ArgumentParser) -> None:
    """The paper's unstated experiment readings a user may change (see canloop.config.experiment)."""
    p.add_argument("--ise", choices=("sampled", "continuous"), default=None,
                   help="ISE definition (default: the loop's, sampled for the paper's)")
    p.add_argument(
        "--reference",
        default=None,
        help="square[:A] (+A, -A between the loop's edges, 15 s and 25 s for the paper's, +A; the paper's loop: "
             "square:1) or step[:A] (0, A between the edges, 0)",
    )


def add_compensator_arguments(p: argparse.ArgumentParser) -> None:
    """--compensator and --buffer (issue 11; canloop.nodes.compensation)."""
    from canloop.config.compensators import REGISTRY

    p.add_argument("--compensator", choices=tuple(REGISTRY), default="none",
                   help="none: the paper's models 1 and 2 (default); buffered: the actuator holds u(k) until the "
                        "fixed instant t_k + d (Luck & Ray); measured: the actuator reports each actuation "
                        "instant and the controller identifies the delay-dependent model (Nilsson et al.); lqg: "
                        "the stochastic-optimal LQG for the delay distribution (Nilsson 1998; the nominal plant, "
                        "the default weights of canloop cost), the actuator reporting each delay")
    p.add_argument("--buffer", type=float, metavar="D",
                   help="buffered: the fixed delay d in seconds, 0 <= d < h (default: the 99th percentile of the "
                        "delay sequence, at least the loop's own delay)")
    p.add_argument("--acknowledge", action="store_true",
                   help="the actuator acknowledges every write (an Actuated frame); the controller then adapts only "
                        "over inputs the plant got and keeps what the plant holds in its own past (issue 9; what "
                        "canloop faults runs; without faults the result is the same)")
    p.add_argument("--measurement-timeout", type=positive_float, metavar="S", default=None,
                   help="when Measurement k has not come S seconds (experiment time) after t_k, the controller "
                        "sends u(k) from the predicted y(k) (issue 9; canloop faults uses 0.02)")


def compensator_fields(args) -> dict:
    """The ExperimentConfig fields --compensator, --buffer, --acknowledge and --measurement-timeout give."""
    return {"compensator": args.compensator, "buffer_s": args.buffer, "acknowledge": args.acknowledge,
            "measurement_timeout_s": args.measurement_timeout}


def message_list(text: str) -> tuple[str, ...]:
    from canloop.config.experiment import LOOP_MESSAGES

    names = tuple(n.strip() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in LOOP_MESSAGES]
    if not names or bad:
        raise argparse.ArgumentTypeError(f"{text!r}: give loop messages separated by commas, of "
                                         f"{', '.join(LOOP_MESSAGES)}")
    return names


def add_condition_arguments(p: argparse.ArgumentParser) -> None:
    """Conditions injected into the loop (issue 12), the same in ``canloop sim`` and ``canloop run``: effects of
    the true plant the nominal model does not hold (:class:`canloop.plant.effects.PlantEffects`, applied by the
    simulation and by the plant process) and frame loss (:class:`canloop.config.experiment.BusFaults`, applied by
    the simulation's bus and by the receiving node processes). All off by default; stored in the configuration,
    so the run directory and the recording carry them."""
    g = p.add_argument_group("injected conditions (all off by default; the recording's configuration holds them)")
    g.add_argument("--gain-ratio", type=positive_float, metavar="R",
                   help="the true plant's gain is R times the nominal one (eq. 1)")
    g.add_argument("--sensor-bias", type=finite_float, metavar="B", help="the sensor reads the plant output + B")
    g.add_argument("--actuator-limit", type=positive_float, metavar="U",
                   help="the actuator clips |u| to U, unknown to the controller (unlike --u-limit)")
    g.add_argument("--noise", type=nonnegative_float, metavar="STD",
                   help="white measurement noise of standard deviation STD (seeded by --seed)")
    g.add_argument("--loss", type=probability, metavar="P",
                   help="each loop frame is lost with probability P: sent on the bus, never received (the fault "
                        "campaign's frame loss, seeded by --seed)")
    g.add_argument("--loss-messages", type=message_list, metavar="NAMES",
                   help="the frames --loss applies to: Measurement, Control or both separated by a comma "
                        "(default both)")


def condition_fields(args) -> dict:
    """The ExperimentConfig fields the injected-condition options give (``effects``, ``bus_faults``)."""
    from canloop.errors import InputError
    from canloop.plant.effects import PlantEffects
    from canloop.config.experiment import BusFaults

    if args.loss_messages is not None and args.loss is None:
        raise InputError("--loss-messages: it says which frames --loss drops; give --loss P too")
    effects = PlantEffects(
        gain_ratio=1.0 if args.gain_ratio is None else args.gain_ratio,
        saturation_limit=args.actuator_limit,
        sensor_bias=args.sensor_bias or 0.0,
        noise_std=args.noise or 0.0,
        seed=args.seed,
    )
    faults = BusFaults(loss=args.loss or 0.0, seed=args.seed,
                       **({} if args.loss_messages is None else {"messages": args.loss_messages}))
    # without a condition, the defaults themselves: the configuration (and its digest) of a nominal run does not
    # change with the seed
    return {"effects": PlantEffects() if effects.nominal else effects,
            "bus_faults": faults if args.loss else BusFaults()}


def condition_text(cfg) -> str:
    """The injected conditions of a configuration in words, ``""`` when there are none."""
    fx, bf = cfg.effects, cfg.bus_faults
    parts = []
    if fx.gain_ratio != 1.0:
        parts.append(f"plant gain x {fx.gain_ratio:g}")
    if fx.sensor_bias:
        parts.append(f"sensor bias {fx.sensor_bias:+g}")
    if fx.saturation_limit is not None:
        parts.append(f"actuator limit +-{fx.saturation_limit:g}")
    if fx.noise_std:
        parts.append(f"measurement noise std {fx.noise_std:g}")
    if bf.loss:
        parts.append(f"frame loss {bf.loss:g} ({', '.join(bf.messages)})")
    return "; injected: " + ", ".join(parts) if parts else ""


def print_json(doc) -> None:
    json.dump(doc, sys.stdout, indent=2, allow_nan=True, default=float)
    sys.stdout.write("\n")


def plots_dir(path: str | None):
    """Create the --plots directory (a clear error when it cannot be), or None."""
    if path is None:
        return None
    from pathlib import Path

    from canloop.errors import InputError

    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"--plots {path}: cannot create the directory: {err.strerror}") from None
    return p


def check_record_path(path) -> None:
    """A --record FILE.mcap a run may write: an .mcap name, not a directory, in a writable folder."""
    import os

    from canloop.errors import InputError

    if path.suffix.lower() != ".mcap":
        raise InputError(f"--record {path}: the recording is an MCAP file; give a name ending in .mcap")
    if path.is_dir():
        raise InputError(f"--record {path}: is a directory; give a file name such as {path / 'run.mcap'}")
    if not path.parent.is_dir():
        raise InputError(f"--record {path}: folder {path.parent} does not exist")
    if not os.access(path.parent, os.W_OK):
        raise InputError(f"--record {path}: folder {path.parent} is not writable")


def port_number(text: str) -> int:
    """A TCP port 0..65535 (0: any free port)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r}: a port is 0..65535 (0: any free port)")
    return v


def check_live_port(host: str, port: int) -> None:
    """The live view's address can be bound now (InputError naming it, and why, when not); port 0 always can."""
    import socket

    from canloop.errors import InputError

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as err:
        raise InputError(f"--live-host {host!r}: not an address of this machine ({err.strerror})") from None
    if port == 0:
        return
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(address)
        except OSError as err:
            raise InputError(f"--live {port}: cannot serve on {host}:{port} ({err.strerror}); choose another "
                             "port, or 0 for any free one") from None


#: (canloop cost, canloop optimum) J of an infinite cost is printed as JSON null (strict JSON has no infinity); mean_square_stable says why
J_HELP = ("J = E[y^2] + rho E[u^2] + W E[z^2], stationary at r = 0 under the noises below, z(k+1) = z(k) + h (r - "
          "y_m) the integral of the error (without the z term the LQG has no integral action); J is null in --json "
          "when it is infinite (not mean-square stable, or no integral action in the controller)")


def add_lqg_weight_arguments(p: argparse.ArgumentParser) -> None:
    """--rho, --integral-weight, --process-noise, --measurement-noise: the criterion J and the LQG design's weights
    (:mod:`canloop.nodes.lqg_weights`, whose defaults the help states)."""
    from canloop.nodes.lqg_weights import (DEFAULT_INTEGRAL_WEIGHT, DEFAULT_MEASUREMENT_NOISE, DEFAULT_PROCESS_NOISE,
                                           DEFAULT_RHO)

    p.add_argument("--rho", type=float, default=DEFAULT_RHO, metavar="R",
                   help=f"the weight of u^2 in J, > 0 (default {DEFAULT_RHO:g}). " + J_HELP)
    p.add_argument("--integral-weight", type=float, default=DEFAULT_INTEGRAL_WEIGHT, metavar="W",
                   help=f"the weight of z^2 in J, > 0, per s^2 (default {DEFAULT_INTEGRAL_WEIGHT:g})")
    p.add_argument("--process-noise", type=float, default=DEFAULT_PROCESS_NOISE, metavar="Q",
                   help="intensity of continuous white noise at the plant input, >= 0, for J, the LQG's filter and "
                        f"the stationary variance (default {DEFAULT_PROCESS_NOISE:g})")
    p.add_argument("--measurement-noise", type=float, default=DEFAULT_MEASUREMENT_NOISE, metavar="V",
                   help="variance of white measurement noise, >= 0, for J, the LQG's filter and the stationary "
                        f"variance (default {DEFAULT_MEASUREMENT_NOISE:g})")


def lqg_weights(args):
    """The :class:`canloop.nodes.lqg_weights.LQGWeights` of the options, each bad value one InputError naming it."""
    import math

    from canloop.errors import InputError
    from canloop.nodes.lqg_weights import LQGWeights

    for flag, value in (("--process-noise", args.process_noise), ("--measurement-noise", args.measurement_noise)):
        if not (math.isfinite(value) and value >= 0):
            raise InputError(f"{flag} {value!r}: must be a finite number >= 0")
    for flag, value in (("--rho", args.rho), ("--integral-weight", args.integral_weight)):
        if not (math.isfinite(value) and value > 0):
            raise InputError(f"{flag} {value!r}: must be a finite number > 0")
    if args.process_noise == 0 and args.measurement_noise == 0:
        raise InputError("--process-noise and --measurement-noise are both 0: J is 0 for every controller and the "
                         "LQG's filter is undefined; give one of them > 0")
    return LQGWeights(args.rho, args.integral_weight, args.process_noise, args.measurement_noise)


def split_delay_specs(text: str) -> list[str]:
    """rd100,normal:0.1,0.02 -> ["rd100", "normal:0.1,0.02"]: a comma before a number continues a family spec."""
    specs: list[str] = []
    for item in text.split(","):
        item = item.strip()
        if specs and item and (item[0].isdigit() or item[0] in ".-") and ":" in specs[-1] \
                and specs[-1].count(",") == 0 and not specs[-1].startswith(("const:", "file:")):
            specs[-1] += "," + item
        elif item:
            specs.append(item)
    return specs
