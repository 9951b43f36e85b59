"""canloop: distributed adaptive control over CAN, after the seed paper "Fractional Dead-time Modeling for Variable
Sampling to Actuation Delay Compensation in Distributed Real-Time Control Systems".

One import namespace, one room (folder) per concern; imports point down only (tests/test_layering.py):

====  =====================  ==========================================================================
rank  package (folder)       what it holds
====  =====================  ==========================================================================
0     ``canloop``            this root: the version, the paper's constants and published numbers
                             (:mod:`canloop.paper`), the error types (:mod:`canloop.errors`), progress
                             lines on a terminal (:mod:`canloop.progress`), atomic writes with the
                             ordinary file mode (:mod:`canloop.files`), the lanes the node and plant maths
                             are written on, one experiment's floats or N's arrays (:mod:`canloop.lanes`),
                             independent tasks shared with forked processes (:mod:`canloop.forks`), the
                             command line's count types (:mod:`canloop.argtypes`)
1     ``canloop.plant``      the plant's maths: eq. 1, discretisation (eqs. 7-19), exact integration, effects
1     ``canloop.busconf``    the bus: DBC, bus configuration, messages, codec, CAN timing, opening buses
1     ``canloop.recording``  the recording format (MCAP): writer, reader, schemas
2     ``canloop.nodes``      the node logic: sensor, identification, design, controller, actuator
3     ``canloop.config``     the configuration: the loop and its file, the experiment, delay sequences, and
                             the nodes every runtime builds from them (``LoopSetup``)
4     ``canloop.sim``        the virtual-time runtime: event loop, tables, sweeps, cost
4     ``canloop.realtime``   the real-process runtime: clock, drivers, plant process, recorder, launcher
5     ``canloop.analysis``   replay, compare, figures, a sweep's summary
5     ``canloop.diagnosis``  diagnose: the nominal model's errors in measured data, their causes, the gain
5     ``canloop.network``    several loops on one network: task schedules, the bus, response-time bounds
6     ``canloop.faults``     the fault campaign and the intruder
7     ``canloop.cli``        the command line, a thin shell over the rest
====  =====================  ==========================================================================

Package data, no code (:mod:`canloop.shipped` finds them through importlib.resources; ``canloop examples DIR``
copies them out to edit): ``canloop.loops`` (loops/), ``canloop.sweeps`` (sweeps/), ``canloop.networks``
(networks/), and the DBC and bus.toml in ``canloop.busconf``.

``import canloop`` is cheap: it imports nothing of canloop. Each room is an attribute loaded when first used
(``canloop.sim`` after ``import canloop``; a module ``__getattr__``, PEP 562), which is also how ``help(canloop)``
lists the rooms under SUBMODULES. ``canloop.__main__``, the ``python -m canloop`` entry point, is the one module
in this root that imports upwards, to :mod:`canloop.cli`. The documentation: docs/ in the repository (and
``canloop --help``).
"""

__version__ = "0.1.0"  # the one place the version is written (pyproject.toml reads it: [tool.setuptools.dynamic])

#: the rooms, lowest rank first (the table above; tests/test_layering.py holds the imports to it)
ROOMS = ("plant", "busconf", "recording", "nodes", "config", "sim", "realtime", "analysis", "diagnosis", "network",
         "faults", "cli")
__all__ = ["__version__", *ROOMS]


def __getattr__(name: str):
    """A room on first use (PEP 562): ``canloop.sim`` imports :mod:`canloop.sim` then."""
    if name in ROOMS:
        import importlib

        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *ROOMS})
