"""The files shipped inside the package, found through :mod:`importlib.resources` and never through a path
relative to a checkout, so that the same call finds them in a checkout, in an editable install and in an
installed wheel.

Package data (pyproject.toml's ``[tool.setuptools.package-data]``), each folder a package holding no code:

==================  ==========  ==============================================================================
package             folder      what it holds
==================  ==========  ==============================================================================
canloop.loops       loops/      the example loop files (``--loop``; :mod:`canloop.config.loop`)
canloop.sweeps      sweeps/     the example sweep files (``canloop sweep``); their loop and network files are
                                named relative to them (``../loops/paper.toml``)
canloop.networks    networks/   the example network files (``canloop network``), their own loops in loops/
canloop.busconf     busconf/    ``canloop.dbc`` and ``bus.toml`` (a room of its own as well: the bus's code)
==================  ==========  ==============================================================================

:func:`copy_examples` is ``canloop examples DIR``: it copies the loops, sweeps and networks out, keeping the
folder layout their relative paths rely on, for a user to edit.

Contract: :func:`shipped_dir` returns a real folder (pip unpacks a wheel onto the file system; a zip import of
canloop is not supported). This root module imports nothing of canloop; the data packages are named as strings.
"""

from __future__ import annotations

import shutil
from importlib.resources import files
from pathlib import Path

#: the example folders ``canloop examples`` copies, and the package each is shipped as
EXAMPLES = {"loops": "canloop.loops", "sweeps": "canloop.sweeps", "networks": "canloop.networks"}
#: every shipped data folder: the examples and the bus's files
SHIPPED = {**EXAMPLES, "busconf": "canloop.busconf"}
#: the file suffixes shipped in those folders (pyproject.toml's package-data says the same)
SHIPPED_SUFFIXES = (".toml", ".dbc", ".json")  # .json: busconf's canloop.dbc.facts.json


def shipped_dir(name: str) -> Path:
    """The folder of shipped data ``name`` (a key of :data:`SHIPPED`), as a :class:`~pathlib.Path`."""
    path = Path(str(files(SHIPPED[name])))
    if not path.is_dir():  # pragma: no cover - only under a zip import, which canloop does not support
        raise RuntimeError(f"canloop's shipped {name}/ is not a folder on disk ({path}); install canloop with pip")
    return path


def shipped_files(name: str) -> list[Path]:
    """The data files under ``shipped_dir(name)`` (recursively; no Python module, no cache), sorted."""
    root = shipped_dir(name)
    return sorted(p for p in root.rglob("*") if p.is_file() and p.suffix in SHIPPED_SUFFIXES)


def copy_examples(dest: str | Path) -> list[Path]:
    """Copy the shipped loops, sweeps and networks into ``dest`` (``dest/loops``, ``dest/sweeps``,
    ``dest/networks``, subfolders kept) and return the files written. Raises :class:`FileExistsError` naming
    the first file that already exists, before anything is written (nothing is ever overwritten)."""
    dest = Path(dest)
    plan = []
    for name in EXAMPLES:
        root = shipped_dir(name)
        plan += [(src, dest / name / src.relative_to(root)) for src in shipped_files(name)]
    for _, target in plan:
        if target.exists() or target.is_symlink():
            raise FileExistsError(str(target))
    for src, target in plan:
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, target)
    return [target for _, target in plan]
