"""The Dask worker plugin of ``--cluster`` sweeps, which ships a sweep's FMUs to every worker;
it imports ``distributed``, so only the Dask path imports this module (the 'cluster' extra)."""
from __future__ import annotations

from pathlib import Path

from distributed.diagnostics.plugin import WorkerPlugin

__all__ = ["ShipFmus"]


class ShipFmus(WorkerPlugin):
    """Writes a bundle's FMUs into each worker's local directory when the worker starts (the
    scheduler keeps the plugin and sends it to workers that join or restart later).

    ``install(bundle, folder, nthreads)`` (a module-level function, pickled by reference) does
    the work on the worker: :func:`orchestrator.sweeps.child.install_bundle`.
    """

    idempotent = True

    def __init__(self, bundle, install):
        self.bundle = bundle
        self.install = install
        self.name = f"morphsurf-fmus-{bundle.digest}"

    def setup(self, worker):
        self.install(self.bundle, Path(worker.local_directory) / "morphsurf-fmus", worker.state.nthreads)
