"""The experiment of sections 4-5: reference, duration, ISE window, and the improvement metric.

Readings of what the paper leaves unstated (each one a field here, so ``canloop table --sensitivity`` can vary it):

- Reference: "a step signal with edges at t = 15 s and t = 25 s", amplitude not given. Default: a square wave
  between +1 and -1 (r = +1 from t = 0, -1 on [15, 25), +1 after): with the sampled ISE it gives 6.18 for the
  reference row against the paper's 6.24 (1 % low). The alternative ``step`` (0 -> 1 at 15 s -> 0 at 25 s) gives
  about 1.5, a quarter of it: its two edges have half the height.
- ISE: h * sum of (r(k) - y(k))^2 over the samples in [13 s, 38 s] (``sampled``, default: it reproduces the
  reference row, 6.18 against 6.24) or the integral of the continuous error (``continuous``: 5.90, 5.4 % low,
  outside the 5 % the reading must meet). Both are always computed and reported.
- Improvement: (ISE_1 - ISE_2) / (ISE_1 - ISE_ref), the paper's last column, in percent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from canloop import paper, settings_json
from canloop.busconf.canbus import PeriodicSource
from canloop.errors import InputError
from canloop.nodes.actuator import WatchdogSettings
from canloop.nodes.controller import ControllerSettings
from canloop.nodes.design import DesignChoice
from canloop.nodes.identification import RLSSettings
from canloop.nodes.steps import inside_window
from canloop.plant.effects import PlantEffects
from canloop.plant.model import ContinuousPlant, paper_plant


@dataclass(frozen=True)
class Reference:
    kind: str = "square"  # "square": +a, -a on [edge0, edge1), +a; "step": 0, a on [edge0, edge1), 0
    amplitude: float = 1.0
    edges_s: tuple[float, float] = paper.REFERENCE_EDGES_S

    def __call__(self, t: float) -> float:
        inside = self.edges_s[0] <= t < self.edges_s[1]
        if self.kind == "square":
            return -self.amplitude if inside else self.amplitude
        return self.amplitude if inside else 0.0

    @classmethod
    def parse(cls, spec: str) -> "Reference":
        """``square``, ``square:A``, ``step`` or ``step:A`` (A the amplitude, default 1)."""
        kind, _, amp = spec.partition(":")
        try:
            amplitude = float(amp) if amp else 1.0
        except ValueError:
            amplitude = float("nan")
        if kind not in ("square", "step") or not math.isfinite(amplitude):
            raise InputError(f"reference {spec!r}: use square[:AMPLITUDE] or step[:AMPLITUDE], e.g. step:2")
        return cls(kind, amplitude)

    @property
    def spec(self) -> str:
        return f"{self.kind}:{self.amplitude:g}"

    def values(self, t: np.ndarray) -> np.ndarray:
        inside = (t >= self.edges_s[0]) & (t < self.edges_s[1])
        if self.kind == "square":
            return np.where(inside, -self.amplitude, self.amplitude)
        return np.where(inside, self.amplitude, 0.0)


@dataclass(frozen=True)
class NodeTiming:
    """Computation times of the nodes in the virtual-time runtime (what TrueTime's kernel blocks model)."""

    sensor_s: float = 0.0002
    controller_s: float = 0.001
    actuator_s: float = 0.0002


LOOP_MESSAGES = ("Measurement", "Control")
#: what the bus faults can hit: the loop's frames, the actuator's reports (Actuated: the measured compensator's
#: delays, the acknowledgements of ``ExperimentConfig.acknowledge``) and the controller's substitution values
#: (the watchdog action ``substitute``), which have fault streams of their own
FAULTABLE_MESSAGES = LOOP_MESSAGES + ("Actuated", "Substitute")
INTRUDER_KINDS = ("random", "forged", "replay")


@dataclass(frozen=True)
class BusFaults:
    """Faults of the control network injected by the virtual-time runtime (issue 5; all off by default).

    When any is set, every loop frame is encoded by the DBC codec (AUTOSAR E2E profile 2, sequence counter) and
    received through :class:`canloop.busconf.codec.Receiver`, exactly as the node processes do, so a corrupted,
    duplicated, stale or foreign frame is rejected by the real checks, not by a flag. Per frame of a message in
    ``messages`` sent inside ``window_s``, independently (seeded by ``seed``; the actuator's Actuated reports
    draw from a stream of their own, so the loop's frames meet the same faults with and without them):

    - ``loss``: the frame is sent (it occupies the bus) but never received;
    - ``duplicate``: it is received twice (the second copy one frame time later, like a retransmission);
    - ``reorder``: it is held back ``reorder_delay_periods`` h, so it arrives after newer frames;
    - ``corrupt``: one data byte is XORed with a non-zero random byte after the link layer (CAN's CRC-15 did
      not catch it). CRC-8 detects every error burst of 8 bits or fewer, so each such frame is rejected.

    Intruder (a node that is not in the loop, sending with Control's identifier every ``intruder_period_s``
    inside ``window_s``): ``random`` (8 random bytes), ``forged`` (the DBC layout, the next k and a plausible
    counter, u = ``intruder_u``, but the E2E CRC computed without the message's data IDs: the protection an
    intruder without them cannot produce), ``replay`` (a valid Control frame recorded ``replay_lag`` frames
    earlier, sent unchanged).

    ``encode_frames`` runs the framed path without faults (it gives the same result, to the bit, as the
    default path that applies the frames' quantisation without encoding them).
    """

    loss: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    corrupt: float = 0.0
    messages: tuple[str, ...] = FAULTABLE_MESSAGES
    window_s: tuple[float, float] = (0.0, math.inf)
    reorder_delay_periods: float = 1.5
    intruder: str | None = None
    intruder_period_s: float = 0.0
    intruder_u: float = 10.0
    replay_lag: int = 5
    encode_frames: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("loss", "duplicate", "reorder", "corrupt"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0.0 <= value <= 1.0):
                raise InputError(f"bus fault {name} = {value!r}: must be a probability in [0, 1]")
        for name in self.messages:
            if name not in FAULTABLE_MESSAGES:
                raise InputError(f"bus fault message {name!r}: must be one of {', '.join(FAULTABLE_MESSAGES)}")
        if self.intruder is not None and self.intruder not in INTRUDER_KINDS:
            raise InputError(f"intruder {self.intruder!r}: must be one of {', '.join(INTRUDER_KINDS)}")
        if self.intruder is not None and not self.intruder_period_s > 0:
            raise InputError(f"intruder period {self.intruder_period_s!r} s: must be > 0")
        if not (self.window_s[0] <= self.window_s[1]):
            raise InputError(f"bus fault window {self.window_s!r}: start must not be after end")
        if not self.reorder_delay_periods > 0:
            raise InputError(f"reorder delay {self.reorder_delay_periods!r} periods: must be > 0")
        if self.replay_lag < 1:
            raise InputError(f"replay lag {self.replay_lag!r}: must be >= 1 frame")

    @property
    def active(self) -> bool:
        """True when the framed path runs (a fault, an intruder or ``encode_frames``)."""
        return bool(self.encode_frames or self.intruder or self.loss or self.duplicate or self.reorder
                    or self.corrupt)

    def inside(self, t: float) -> bool:
        return self.window_s[0] <= t <= self.window_s[1]

    def frame_draws(self):
        """The fault draws of the loop's frames, one tuple (four uniforms: loss, duplicate, reorder, corrupt; the
        corrupted byte; its XOR mask) per loop frame in the order the frames are sent, whatever the rates (so
        the fault stream does not shift with them)."""
        rng = np.random.default_rng(np.random.SeedSequence([int(self.seed), 0xFA017]))
        while True:
            yield rng.random(4), int(rng.integers(0, 8)), int(rng.integers(1, 256))

    @property
    def loss_only(self) -> bool:
        """Frame loss and nothing else: what the node processes emulate (:meth:`loss_schedule`)."""
        return not (self.duplicate or self.reorder or self.corrupt or self.intruder)

    def loss_schedule(self, n: int, h: float) -> dict[str, np.ndarray]:
        """Which frames of samples 0..n-1 the loss drops, per loop message (a boolean array over k): the draws
        of :meth:`frame_draws` in the loop's order of frames, Measurement(k) then Control(k), a lost
        Measurement sending no Control (its controller never computed one). Exactly the frames the virtual-time
        bus drops when loss is the only fault; a frame counts as inside ``window_s`` when its sampling instant
        k h is (the simulation asks at the instant the frame is ready, a fraction of a millisecond later). The
        node processes drop these frames on arrival (:mod:`canloop.realtime.drivers`), so emulation and
        simulation lose the same frames."""
        if not self.loss_only:
            raise ValueError("loss_schedule: only frame loss is emulated by a schedule (no duplicate, reorder, "
                             "corrupt or intruder)")
        lost = {name: np.zeros(n, bool) for name in LOOP_MESSAGES}
        draws = self.frame_draws()
        for k in range(n):
            for name in LOOP_MESSAGES:
                draw = next(draws)[0]
                if name in self.messages and self.inside(k * h) and draw[0] < self.loss:
                    lost[name][k] = True
                    break  # a lost Measurement: no Control frame for this sample
        return lost


@dataclass(frozen=True)
class LoopSettings:
    """The loop an experiment runs (the group ``loop`` of :class:`ExperimentConfig`): the plant, the sampling
    period, the design, the identification, the reference, the ISE window, the duration and the controller's u
    limit. :class:`Loop` is the same with the loop file's name and description."""

    plant: ContinuousPlant = field(default_factory=paper_plant)
    h: float = paper.H_S
    design: DesignChoice = field(default_factory=DesignChoice)  # the closed-loop and observer poles (section 3.2)
    extra_pole: float = 0.0
    rls: RLSSettings = field(default_factory=RLSSettings)
    reference: Reference = field(default_factory=Reference)
    ise_window_s: tuple[float, float] = paper.ISE_WINDOW_S
    ise_definition: str = "sampled"  # or "continuous"
    duration_s: float = paper.DURATION_S
    u_limit: float | None = None

    #: the fields of the loop proper (all but a loop file's name and description)
    CONFIG_FIELDS = ("plant", "h", "design", "extra_pole", "rls", "reference", "ise_window_s", "ise_definition",
                     "duration_s", "u_limit")
    #: what makes two loops different loops: the plant, the period, the design and the identification (the
    #: reference, the ISE window, the duration and the u limit are also the command's to override: --reference,
    #: --ise, --duration, --u-limit)
    IDENTITY_FIELDS = ("plant", "h", "design", "extra_pole", "rls")

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise InputError(f"duration {self.duration_s!r} s: must be a number > 0")
        if not (math.isfinite(self.h) and self.h > 0):
            raise InputError(f"sampling period {self.h!r} s: must be a number > 0")
        if self.ise_definition not in ("continuous", "sampled"):
            raise InputError(f"ISE definition {self.ise_definition!r}: use continuous or sampled")

    def fields(self) -> dict:
        return {name: getattr(self, name) for name in self.CONFIG_FIELDS}

    @property
    def order(self) -> int:
        return self.plant.order


@dataclass(frozen=True)
class Loop(LoopSettings):
    """One loop as a loop file names it (:mod:`canloop.config.loop`): :class:`LoopSettings` and the file's name and
    description (which are the file's, not an experiment's: the configuration holds the loop proper)."""

    name: str = "paper"
    description: str = ""

    def experiment(self, **changes) -> "ExperimentConfig":
        """An experiment of this loop (``changes``: the other fields, model, delay, seed, ...)."""
        return ExperimentConfig(loop=self, **changes)

    @classmethod
    def of(cls, cfg: "ExperimentConfig", name: str = "") -> "Loop":
        """The loop an experiment runs (a recording's configuration carries it)."""
        return cls(**cfg.loop.fields(), name=name or "recorded")

    def differences(self, cfg: "ExperimentConfig") -> list[str]:
        """The fields on which the loop ``cfg`` runs differs from this one (:data:`IDENTITY_FIELDS`; empty: the
        same loop)."""
        return [f for f in self.IDENTITY_FIELDS if getattr(self, f) != getattr(cfg.loop, f)]


@dataclass(frozen=True)
class Delays:
    """The sampling-to-actuation delay the actuator injects: a spec of :mod:`canloop.config.delays`."""

    spec: str = "rd100"


@dataclass(frozen=True)
class Bus:
    """The control network: its bit rate, the other nodes' traffic on it, and the nodes' computation times."""

    bitrate_bps: int = 500_000
    interference: tuple[PeriodicSource, ...] = ()  # other nodes' traffic on the same bus
    timing: NodeTiming = field(default_factory=NodeTiming)

    def __post_init__(self) -> None:
        if self.bitrate_bps <= 0:
            raise InputError(f"bit rate {self.bitrate_bps!r}: must be > 0 bit/s")


@dataclass(frozen=True)
class Faults:
    """What is injected beside the delay: the bus faults (issue 5), the plant's effects and the controller
    node's restarts: it dies at t_down and a new one starts at t_up, for each (t_down, t_up), resuming from the
    last estimate (``estimate``) or re-initialised (``initial``): AdaptiveController.resume."""

    bus: BusFaults = field(default_factory=BusFaults)
    effects: PlantEffects = field(default_factory=PlantEffects)
    controller_restarts: tuple[tuple[float, float], ...] = ()
    restart_from: str = "estimate"

    def __post_init__(self) -> None:
        for down, up in self.controller_restarts:
            if not (0 <= down <= up):
                raise InputError(f"controller restart ({down!r}, {up!r}) s: need 0 <= t_down <= t_up")
        if self.restart_from not in ("estimate", "initial"):
            raise InputError(f"restart_from {self.restart_from!r}: use estimate or initial")


@dataclass(frozen=True)
class Supervision:
    """The loop's supervision (issue 9), all off in the paper's loop:

    - ``watchdog``: the actuator's watchdog (:class:`~canloop.nodes.actuator.WatchdogSettings`);
    - ``acknowledge``: the actuator acknowledges every write (an Actuated frame, as the measured compensator's
      reports); the controller then knows which inputs the plant got, adapts only over those and keeps the held
      value in its own past (:mod:`canloop.nodes.supervision`);
    - ``measurement_timeout_s``: the controller computes u(k) from the predicted y(k) when Measurement k has not
      come this long after t_k (experiment seconds; :class:`canloop.nodes.steps.ControllerNode`). None: it waits.
    """

    watchdog: WatchdogSettings | None = None
    acknowledge: bool = False
    measurement_timeout_s: float | None = None


@dataclass(frozen=True)
class Compensation:
    """The delay compensator (issue 11): a name of the registry :data:`canloop.config.compensators.REGISTRY`
    (``none``: the paper's models 1 and 2; ``buffered``: the actuator holds u(k) until t_k + d; ``measured``:
    the actuator reports each actuation instant), and the buffer's d (``buffer_s``; None: the
    ``buffer_percentile``-th percentile of the delays, :func:`canloop.config.setup.default_buffer_s`)."""

    name: str = "none"
    buffer_s: float | None = None
    buffer_percentile: float = 99.0

    def __post_init__(self) -> None:
        from .compensators import compensator

        compensator(self.name)
        if not (math.isfinite(self.buffer_percentile) and 0.0 < self.buffer_percentile <= 100.0):
            raise InputError(f"buffer percentile {self.buffer_percentile!r}: must be in (0, 100]")

    @property
    def entry(self):
        """The registry's entry (:class:`canloop.config.compensators.CompensatorEntry`)."""
        from .compensators import compensator

        return compensator(self.name)


#: the groups of an experiment's configuration, by field name
GROUPS = {"loop": LoopSettings, "delays": Delays, "bus": Bus, "faults": Faults, "supervision": Supervision,
          "compensation": Compensation}

#: the flat names every command, sweep file and the paper's readings use, each the field of one group: keyword
#: arguments of :class:`ExperimentConfig` and attributes of it (``cfg.delay`` is ``cfg.delays.spec``)
SHORTHAND: dict[str, tuple[str, str]] = {
    **{name: ("loop", name) for name in LoopSettings.CONFIG_FIELDS},
    "delay": ("delays", "spec"),
    "bitrate_bps": ("bus", "bitrate_bps"),
    "interference": ("bus", "interference"),
    "timing": ("bus", "timing"),
    "bus_faults": ("faults", "bus"),
    "effects": ("faults", "effects"),
    "controller_restarts": ("faults", "controller_restarts"),
    "restart_from": ("faults", "restart_from"),
    "watchdog": ("supervision", "watchdog"),
    "acknowledge": ("supervision", "acknowledge"),
    "measurement_timeout_s": ("supervision", "measurement_timeout_s"),
    "compensator": ("compensation", "name"),
    "buffer_s": ("compensation", "buffer_s"),
    "buffer_percentile": ("compensation", "buffer_percentile"),
}


def canonical_path(path: str) -> str:
    """A field path of :class:`ExperimentConfig` with a shorthand first name spelled out (``bus_faults.loss`` ->
    ``faults.bus.loss``, ``compensator`` -> ``compensation.name``); any other path as it is."""
    head, dot, rest = path.partition(".")
    if head in SHORTHAND:
        group, name = SHORTHAND[head]
        return f"{group}.{name}{dot}{rest}"
    return path


@dataclass(frozen=True, init=False)
class ExperimentConfig:
    """One experiment: the controller's model (1: eq. 20, 2: eq. 21), the seed of every random draw, and the
    groups: the loop, the delays, the bus, the faults, the supervision and the compensation (:data:`GROUPS`).

    Built from groups (``ExperimentConfig(loop=..., compensation=Compensation("buffered"))``), from the flat
    shorthand of :data:`SHORTHAND` (``ExperimentConfig(model=1, delay="rd75", buffer_s=0.2)``), or both (the
    shorthand is applied to the groups given). The shorthand names read the groups' fields too."""

    model: int = 2
    seed: int = 0
    loop: LoopSettings = field(default_factory=LoopSettings)
    delays: Delays = field(default_factory=Delays)
    bus: Bus = field(default_factory=Bus)
    faults: Faults = field(default_factory=Faults)
    supervision: Supervision = field(default_factory=Supervision)
    compensation: Compensation = field(default_factory=Compensation)

    def __init__(self, model: int = 2, seed: int = 0, loop: LoopSettings | None = None, delays: Delays | None = None,
                 bus: Bus | None = None, faults: Faults | None = None, supervision: Supervision | None = None,
                 compensation: Compensation | None = None, **shorthand) -> None:
        given = {"loop": loop, "delays": delays, "bus": bus, "faults": faults, "supervision": supervision,
                 "compensation": compensation}
        groups = {name: given[name] if given[name] is not None else cls() for name, cls in GROUPS.items()}
        if type(groups["loop"]) is not LoopSettings:  # a loop file's Loop: its name and description stay the file's
            groups["loop"] = LoopSettings(**groups["loop"].fields())
        changes: dict[str, dict] = {}
        for name, value in shorthand.items():
            if name not in SHORTHAND:
                raise TypeError(f"ExperimentConfig() got an unexpected keyword argument {name!r}")
            group, inner = SHORTHAND[name]
            changes.setdefault(group, {})[inner] = value
        for group, values in changes.items():
            groups[group] = replace(groups[group], **values)
        object.__setattr__(self, "model", model)
        object.__setattr__(self, "seed", seed)
        for name, value in groups.items():
            object.__setattr__(self, name, value)
        self.__post_init__()

    def __post_init__(self) -> None:
        if self.model not in (1, 2):
            raise InputError(f"model {self.model!r}: must be 1 or 2")
        self.compensation.entry.check(self)
        timeout = self.measurement_timeout_s
        if timeout is not None and not (isinstance(timeout, (int, float)) and 0.0 < timeout < self.h):
            raise InputError(f"measurement timeout {timeout!r} s: must be within the sampling "
                             f"period, 0 < timeout < h = {self.h:g} s")

    @property
    def loop_name(self) -> str:
        """What the table rows call this loop: ``model 1``, ``model 2``, ``buffered`` or ``measured``."""
        return self.compensation.entry.label(self.model)

    @property
    def n_samples(self) -> int:
        """Samples k = 0 .. n-1 with t_k = k h inside [0, duration]."""
        return int(math.floor(self.duration_s / self.h + 1e-9)) + 1

    def controller_settings(self) -> ControllerSettings:
        rls = self.rls
        if rls.theta0 is None:  # start from this experiment's nominal plant (eq. 10 at tau = 0)
            from canloop.nodes.identification import n_b
            from canloop.plant.model import discrete_parameters

            theta0 = discrete_parameters(self.plant, self.h, 0.0, n_b(self.model, self.plant.order))
            rls = replace(rls, theta0=tuple(float(v) for v in theta0))
        return ControllerSettings(
            model=self.model,
            order=self.plant.order,
            rls=rls,
            design=self.design_spec(),
            u_limit=self.u_limit,
            acknowledged=self.acknowledge,
            watchdog=self.watchdog,
            measurement_timeout_s=self.measurement_timeout_s,
        )

    def design_spec(self):
        """The pole placement's specification for this loop (:class:`canloop.nodes.design.DesignSpec`)."""
        return self.design.spec(self.h, self.extra_pole)

    def with_(self, **changes) -> "ExperimentConfig":
        return replace(self, **changes)

    def reseeded(self, seed: int) -> "ExperimentConfig":
        """This configuration with another seed: ``replace(self, seed=seed)``, equal to it field by field, without
        building and checking the groups again (the seed changes no check; the groups are this one's objects). A
        sweep's rows are the seeds of each configuration: 2 us a row instead of 12."""
        other = object.__new__(ExperimentConfig)
        other.__dict__.update(self.__dict__)
        object.__setattr__(other, "seed", seed)
        return other

    # -- the one serialisation (canloop.settings_json) ------------------------------------------------------
    def to_json(self) -> dict:
        """Every field, nested settings included, as strict JSON, with ``version`` (:data:`CONFIG_VERSION`).
        What a run directory, a recording's metadata and a sweep row's hash hold; :meth:`from_json` reads it
        back equal."""
        return {"version": CONFIG_VERSION, **settings_json.dump(self)}

    @classmethod
    def from_json(cls, data: object, where: str = "config") -> "ExperimentConfig":
        """The configuration :meth:`to_json` wrote; also a document without ``version`` (recordings made before
        it existed: the fields they have, the others at their defaults; :func:`legacy_note` says so). A bad
        value is one :class:`InputError` naming its key (``config.bus_faults.loss``)."""
        if not isinstance(data, dict):
            raise InputError(f"{where}: {data!r} is not an object of configuration fields")
        data = dict(data)
        version = data.pop("version", None)
        if version is None:
            for key in _LEGACY_KEYS:  # written beside the configuration by canloop before version 1
                data.pop(key, None)
        flat = version in (None, 1)
        if flat:
            data = grouped(data)
        elif version != CONFIG_VERSION:
            raise InputError(f"{where}.version {version!r}: this canloop reads configuration versions 1 and "
                             f"{CONFIG_VERSION} (and unversioned ones); upgrade canloop to read this file")
        try:
            return settings_json.load(cls, data, where)
        except InputError as err:
            if not flat:
                raise
            raise InputError(as_written_flat(str(err), where)) from None

    def digest(self, salt: str = "") -> str:
        """SHA-256 of the canonical JSON of :meth:`to_json` (and ``salt``): the identity of one experiment."""
        return settings_json.digest(self.to_json(), salt)


def _shorthand_property(name: str, group: str, inner: str) -> property:
    def get(self):
        return getattr(getattr(self, group), inner)

    get.__name__ = name
    return property(get, doc=f"``{group}.{inner}`` (shorthand)")


for _name, (_group, _inner) in SHORTHAND.items():
    setattr(ExperimentConfig, _name, _shorthand_property(_name, _group, _inner))

#: 2: the groups (version 1 was the flat fields of :data:`SHORTHAND`, read by :meth:`ExperimentConfig.from_json`)
CONFIG_VERSION = 2
_LEGACY_KEYS = ("n_samples", "speed")


def as_written_flat(text: str, where: str) -> str:
    """An error's key paths under ``where`` spelled with the shorthand (``config.faults.bus.loss`` ->
    ``config.bus_faults.loss``): what a document of flat fields called the key."""
    for name, (group, inner) in SHORTHAND.items():
        for end in (".", ":", "[", " "):
            text = text.replace(f"{where}.{group}.{inner}{end}", f"{where}.{name}{end}")
    return text


def grouped(data: dict) -> dict:
    """A document of flat fields (version 1, an unversioned recording, a sweep file's ``[base]`` table), each
    shorthand field moved into its group; the groups' own keys as they are (a group given both ways is merged)."""
    out: dict = {}
    for key, value in data.items():
        if key in SHORTHAND:
            group, inner = SHORTHAND[key]
            out.setdefault(group, {})[inner] = value
        elif key in GROUPS and isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = {**value, **out[key]}
        else:
            out[key] = value
    return out


def config_field(doc: object, name: str, default=None):
    """The JSON value of field ``name`` (a top-level field, or a shorthand name of :data:`SHORTHAND`) in a
    configuration document of any version (grouped, or flat as version 1 and older recordings wrote it);
    ``default`` when the document does not have it."""
    if not isinstance(doc, dict):
        return default
    if name in doc:
        return doc[name]
    if name in SHORTHAND:
        group, inner = SHORTHAND[name]
        value = doc.get(group)
        if isinstance(value, dict) and inner in value:
            return value[inner]
    return default


def legacy_note(data: object) -> str | None:
    """What reading a configuration without ``version`` means, or None for a versioned one."""
    if not isinstance(data, dict) or "version" in data:
        return None
    known = sorted(k for k in data if k not in _LEGACY_KEYS)
    return (f"configuration written before version 1 (it has no version): read its {len(known)} fields "
            f"({', '.join(known)}); any other field takes its default")


#: A loop whose output leaves DIVERGED_FACTOR times the reference's amplitude (or any finite number) has lost
#: control: its ISE is not a performance figure. The fault campaign calls 5 times the amplitude unsafe; the
#: largest |y| over the 30-seed table under both reference readings is 4.5 times the amplitude (model 1, rd100,
#: seed 11, step 0 -> 2 -> 0: the near-divergent transient the README names), so 100 is far beyond anything a
#: loop in control does, and a run that reaches it is reported as diverged.
DIVERGED_FACTOR = 100.0


def diverged(y: np.ndarray, reference: "Reference") -> bool:
    """True when the output left the sane bound (:data:`DIVERGED_FACTOR`) or stopped being a finite number."""
    measured = y[~np.isnan(y)]
    bound = DIVERGED_FACTOR * max(abs(reference.amplitude), 1.0)
    return bool(measured.size and (not np.all(np.isfinite(measured)) or np.max(np.abs(measured)) > bound))


def ise_coverage(ks, h: float, window: tuple[float, float]) -> dict:
    """Whether the samples ``ks`` (sample indices, t_k = k h) hold every sample of the ISE window: an ISE over
    part of its window (a run stopped early, a truncated recording) is not the paper's figure and must say so.
    ``{"complete", "samples", "samples_expected", "covered_s": [first, last] or None}``."""
    first = math.ceil(window[0] / h - 1e-9)
    last = math.floor(window[1] / h + 1e-9)
    expected = set(range(first, last + 1))
    have = sorted(expected.intersection(int(k) for k in ks))
    return {"complete": len(have) == len(expected), "samples": len(have), "samples_expected": len(expected),
            "covered_s": [have[0] * h, have[-1] * h] if have else None}


def ise_partial_note(coverage: dict, window: tuple[float, float]) -> str:
    """The words a partial ISE is printed with (empty when the window is covered)."""
    if coverage["complete"]:
        return ""
    if coverage["covered_s"] is None:
        return f" (NONE of the window {window[0]:g}-{window[1]:g} s was recorded: no ISE)"
    a, b = coverage["covered_s"]
    return (f" (PARTIAL: {coverage['samples']} of the window's {coverage['samples_expected']} samples, "
            f"{a:.2f}-{b:.2f} s of {window[0]:g}-{window[1]:g} s)")


def ise_sampled(t: np.ndarray, e: np.ndarray, h: float, window: tuple[float, float]) -> float:
    """h * sum of e(k)^2 over the sampling instants inside the window (the controller's running ISE has the same
    window: :func:`canloop.nodes.steps.inside_window`)."""
    inside = inside_window(t, window)
    return float(h * np.sum(e[inside] ** 2))


def ise_continuous(output_at, reference: Reference, window: tuple[float, float], step_s: float = 0.005) -> float:
    """integral of (r(t) - y(t))^2 over the window, y(t) the exact continuous output (``output_at(times)``).

    Composite Simpson on each interval where r is constant (the reference edges are interval ends, so the
    integrand is smooth inside each: y is continuously differentiable, only its second derivative jumps at
    actuation instants).
    """
    cuts = [window[0]] + [e for e in reference.edges_s if window[0] < e < window[1]] + [window[1]]
    total = 0.0
    for a, b in zip(cuts[:-1], cuts[1:]):
        n = max(2, int(math.ceil((b - a) / step_s / 2)) * 2)
        t = np.linspace(a, b, n + 1)
        r = reference((a + b) / 2)
        e2 = (r - output_at(t)) ** 2
        total += (b - a) / (3 * n) * (e2[0] + e2[-1] + 4 * e2[1:-1:2].sum() + 2 * e2[2:-1:2].sum())
    return float(total)


def improvement_pct(ise1: float, ise2: float, ise_ref: float) -> float:
    """(ISE_1 - ISE_2) / (ISE_1 - ISE_ref) in percent: the last column of the paper's second Table 1."""
    den = ise1 - ise_ref
    return float("nan") if den == 0 else 100.0 * (ise1 - ise2) / den
