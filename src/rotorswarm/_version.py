"""The package's version, in a module of its own so that any layer may read it (``rotorswarm.__version__``
re-exports it; :mod:`rotorswarm.sim.results` writes it into every run's metadata)."""

__version__ = "0.1.0"
