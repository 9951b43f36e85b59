"""What a command's start-up imports (issues 24 and 27: a command pays only for what it uses).

Each check runs in a new interpreter and reads its ``sys.modules``: what an import or a run loaded, not how long it
took (the start-up's CPU is measured in benchmarks/bench_sweep.py and benchmarks/bench_diagnose.py, never asserted).
"""

from __future__ import annotations

import json
import subprocess
import sys

#: third-party packages that none of the modules below needs at import (each is loaded where it is used: cantools
#: when a codec is first made, scipy.optimize when a truncated distribution is first solved, Dask when a sweep
#: starts a cluster, matplotlib for a figure, pyarrow for a Parquet file)
NOT_AT_IMPORT = ("cantools", "can", "scipy.optimize", "dask", "distributed", "matplotlib", "pyarrow", "control")


def _loaded(code: str) -> set[str]:
    """The names of ``sys.modules`` after running ``code`` in a new interpreter."""
    probe = code + "\nimport json, sys\nprint(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    return set(json.loads(out.stdout.splitlines()[-1]))


def test_command_modules_import_only_the_standard_library():
    """canloop.cli.app's contract: a command's module imports the numerical stack inside ``run``, so building the
    parser (``canloop --help``, ``canloop CMD --help``, a mistyped flag) loads neither numpy nor scipy."""
    from canloop.cli.app import COMMANDS

    loaded = _loaded("import canloop.cli.app\n" + "\n".join(f"import {m}" for m in COMMANDS.values()))
    assert set(COMMANDS.values()) <= loaded  # the probe did import them
    assert not {"numpy", "scipy", *NOT_AT_IMPORT} & loaded


def test_the_runtimes_tables_and_diagnosis_import_no_codec_solver_cluster_or_plotting():
    """The virtual-time runtimes, the tables and the diagnosis load the DBC reader, the root finder, Dask and
    matplotlib only when a run needs them, not when they are imported."""
    modules = ["canloop.config.experiment", "canloop.sim.loop", "canloop.sim.batch", "canloop.sim.tables",
               "canloop.diagnosis.diagnose", "canloop.diagnosis.selection", "canloop.diagnosis.control_gain"]
    loaded = _loaded("\n".join(f"import {m}" for m in modules))
    assert set(modules) <= loaded and "numpy" in loaded
    assert not set(NOT_AT_IMPORT) & loaded, sorted(set(NOT_AT_IMPORT) & loaded)


def test_a_small_table_runs_in_this_process_without_dask_or_plotting():
    """`canloop table` with little work runs in its own process (cli/commands/table.py's --workers default): the
    run solves the gamma sequences (scipy.optimize) and reads the DBC's facts from the file beside it (so neither
    cantools nor python-can), and starts no Dask cluster, draws nothing and writes no Parquet."""
    loaded = _loaded("import contextlib, io\nfrom canloop.cli.app import main\n"
                     "with contextlib.redirect_stdout(io.StringIO()):\n"
                     "    assert main(['table', '--seeds', '2', '--json']) == 0")
    assert {"scipy.optimize", "canloop.sim.batch"} <= loaded  # what the run does use, loaded by it
    assert not {"dask", "distributed", "matplotlib", "pyarrow", "control", "cantools", "can"} & loaded


def test_each_nodes_warm_up_pays_the_codecs_imports_before_t0():
    """The codec imports cantools when it is first made, not when it is imported; a node process makes it in its
    warm-up (canloop.realtime.warmup), before t = 0, so that no real sample pays for the import. Each node kind in
    a new interpreter: cantools not loaded by the imports, loaded by the warm-up, with the E2E check's module
    (the heartbeat's encode goes through cantools)."""
    for node in ("sensor", "controller", "actuator"):
        loaded = _loaded(
            "import sys\n"
            "from canloop.config.experiment import ExperimentConfig\n"
            "from canloop.config.setup import LoopSetup\n"
            "from canloop.realtime.warmup import warm_up\n"
            "setup = LoopSetup(ExperimentConfig(duration_s=3.0))\n"
            "assert 'cantools' not in sys.modules\n"
            f"warm_up({node!r}, setup, 0)")
        assert {"cantools", "cantools.autosar.end_to_end"} <= loaded, node
