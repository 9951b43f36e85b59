"""canloop's bus: the DBC (frame layouts, E2E), the bus configuration (bus.toml), what the nodes say
(:mod:`.messages`), the frame codec, the CAN timing and arbitration model (:mod:`.canbus`) and the opening of
python-can buses (:mod:`.busio`).

* :mod:`canloop.busconf.codec` -- :class:`FrameCodec` (DBC-driven encode/decode with AUTOSAR E2E profile 2),
  :class:`SequenceGuard`, :class:`Receiver`, :func:`quantiser`.
* :mod:`canloop.busconf.config` -- :func:`load_bus_config`, the one loader of the bus configuration.

Files: ``canloop.dbc`` (single source of truth for frames), ``bus.toml`` (interface, channel, options, bit rate),
``canloop.dbc.facts.json`` (what the virtual-time engines read of the DBC, as cantools reads it, with its SHA-256:
:func:`canloop.busconf.codec.default_facts`).
May import: the root only (no node code: the codec knows the messages, not who sends them). Imported by: nodes
(messages), sim, realtime, analysis, faults, cli.
"""

from canloop.shipped import shipped_dir

BUSCONF_DIR = shipped_dir("busconf")  # package data, found through importlib.resources (canloop.shipped)
DBC_PATH = BUSCONF_DIR / "canloop.dbc"
BUS_TOML_PATH = BUSCONF_DIR / "bus.toml"
