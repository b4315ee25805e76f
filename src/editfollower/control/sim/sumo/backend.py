"""The SUMO installation: which TraCI-compatible module to drive it with, and where its binaries are.

``libsumo`` runs SUMO as a library inside this process (one simulation at a time, so runs are sequential, each
closed before the next starts); ``traci`` runs the ``sumo`` binary of ``eclipse-sumo`` as a subprocess over a
socket (slower). ``backend="auto"`` picks the first that imports. libsumo prints a notice at import when
pyarrow's version differs from the libarrow it was built with; it concerns SUMO's own Parquet output, which this
package does not use (fcd is written as XML and converted here), so the notice is silenced.
"""

from __future__ import annotations

import contextlib
import io
import os
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

from editfollower.core.errors import EditFollowerError, MissingDependencyError

INSTALL_HINT = "pip install editfollower[sumo]"


@dataclass(frozen=True)
class Backend:
    """A usable SUMO: ``name`` (libsumo or traci), the TraCI-compatible ``module``, the binaries' paths."""

    name: str
    module: ModuleType
    sumo_binary: Path
    netconvert: Path


def sumo_home() -> Path | None:
    """SUMO's installation: the ``eclipse-sumo`` package's, else ``$SUMO_HOME`` if it holds the binaries."""
    try:
        import sumo

        return Path(sumo.SUMO_HOME)
    except ImportError:
        env = os.environ.get("SUMO_HOME")
        return Path(env) if env and (Path(env) / "bin" / "sumo").exists() else None


def load_backend(name: str = "auto") -> Backend:
    """Import SUMO: ``libsumo`` (in-process), ``traci`` (the ``sumo`` binary as a subprocess) or ``auto``.

    Sets ``SUMO_HOME`` (if unset) to the installation found, where SUMO looks for its type maps and schemas.

    Raises:
        MissingDependencyError: SUMO (or the asked-for backend) is not installed, naming the extra to install.
        EditFollowerError: an unknown backend name.
    """
    if name not in ("auto", "libsumo", "traci"):
        raise EditFollowerError(f"unknown SUMO backend {name!r}; use auto, libsumo or traci")
    home = sumo_home()
    if home is None:
        raise MissingDependencyError(f"SUMO is not installed (eclipse-sumo): {INSTALL_HINT}")
    binaries = home / "bin"
    netconvert, sumo_binary = binaries / "netconvert", binaries / "sumo"
    for binary in (netconvert, sumo_binary):
        if not binary.exists():
            raise MissingDependencyError(f"SUMO's {binary.name} is missing at {binary}: {INSTALL_HINT}")
    os.environ.setdefault("SUMO_HOME", str(home))  # SUMO finds its type maps and XML schemas there
    errors = []
    if name in ("auto", "libsumo"):
        try:
            with contextlib.redirect_stdout(io.StringIO()):  # libsumo's pyarrow-version notice (see above)
                import libsumo
            return Backend("libsumo", libsumo, sumo_binary, netconvert)
        except (ImportError, OSError) as error:
            errors.append(f"libsumo: {error}")
            if name == "libsumo":
                raise MissingDependencyError(f"libsumo cannot be imported ({error}): {INSTALL_HINT}") from error
    try:
        import traci
    except ImportError as error:
        errors.append(f"traci: {error}")
        reasons = "; ".join(errors)
        raise MissingDependencyError(
            f"neither libsumo nor traci can be imported ({reasons}): {INSTALL_HINT}"
        ) from error
    return Backend("traci", traci, sumo_binary, netconvert)


def sumo_available() -> str | None:
    """None if SUMO can be used here, else the reason (for skipping tests and for the CLI's messages)."""
    try:
        load_backend("auto")
    except MissingDependencyError as error:
        return str(error)
    return None
