"""Real data shipped with the package, so a fresh install runs without any download."""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path


@dataclass(frozen=True)
class BundledDataset:
    """A dataset shipped as package data.

    Attributes:
        name: the name ``editfollower extract`` accepts in place of a path.
        source: the loader that reads it.
        folder: folder inside this package.
        description: one line for ``editfollower datasets``.
        license: its license (the LICENSE or copyright.txt and NOTICE.md files travel with it).
        store: for a dataset shipped as an event store already extracted, its file name inside ``folder``
            (read with :func:`editfollower.data.store.read_events`); ``""`` for raw files a loader reads.
    """

    name: str
    source: str
    folder: str
    description: str
    license: str
    store: str = ""

    @property
    def path(self) -> Path:
        """Where the files are installed."""
        return Path(str(resources.files(__package__).joinpath(self.folder)))


BUNDLED: dict[str, BundledDataset] = {
    "fhwa": BundledDataset(
        name="fhwa",
        source="fhwa",
        folder="fhwa-to21426",
        description="FHWA To-21-426 car-following pairs, 10 Hz: humans behind human-driven (HV/) and "
        "ACC-equipped (CAV/) leaders",
        license="Apache-2.0",
    ),
    "zalazone": BundledDataset(
        name="zalazone",
        source="openacc",
        folder="openacc-zalazone",
        description="JRC OpenACC ZalaZone campaign, 10 Hz: 10 commercial ACC cars in platoons, S/M/L time-gap "
        "settings (an event store: meta holds acc, distance_setting, follower make)",
        license="CC-BY-4.0",
        store="events.parquet",
    ),
}


def bundled(name: str) -> BundledDataset:
    """The bundled dataset ``name``; an unknown name lists the known ones."""
    from editfollower.core.errors import DataError

    if name not in BUNDLED:
        raise DataError(f"no bundled dataset {name!r}; bundled: {', '.join(BUNDLED)}")
    return BUNDLED[name]
