"""One random generator per vehicle, drawn together: row ``i`` of every draw comes from generator ``i``.

A flight draws its noise from one :class:`numpy.random.Generator` (:mod:`rotorswarm.sim.assembly`):
motion capture, IMU, turbulence and plant variation all ask it for arrays with a leading vehicle axis,
``standard_normal((n, k))``. :class:`VehicleGenerators` answers the same calls for the independent
trials of a batched sweep (:mod:`rotorswarm.sweep`), each flown as one vehicle of one simulation: it
gives vehicle ``i`` the next ``k`` values of generator ``i``'s stream, so vehicle ``i`` sees exactly the
numbers that the same trial flown alone, as a one-vehicle flight seeded with ``seeds[i]``, draws.

That rests on a property of NumPy's generators that the tests pin: the standard normals of one
generator form one stream however they are cut into calls (``standard_normal(3)`` twice gives
``standard_normal(6)``), and ``normal(loc, scale)`` is ``loc + scale · standard_normal``. The streams
are therefore read ahead in blocks, ``block`` values per vehicle at a time, so a thousand vehicles cost
a thousand generator calls per block rather than per draw.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from rotorswarm.errors import ConfigError


class VehicleGenerators:
    """Per-vehicle generators behind the two methods of :class:`numpy.random.Generator` a flight uses.

    Parameters
    ----------
    seeds : sequence of int
        One seed per vehicle; generator ``i`` is ``numpy.random.default_rng(seeds[i])``.
    block : int
        Standard normals read ahead per vehicle at a time.

    Attributes
    ----------
    n : int
        The number of vehicles (every draw's leading dimension).
    """

    def __init__(self, seeds: Sequence[int], block: int = 2048) -> None:
        if len(seeds) == 0:
            raise ConfigError("seeds", "needs at least one seed")
        if block < 1:
            raise ConfigError("block", f"must be >= 1, got {block}")
        self.n = len(seeds)
        self._generators = [np.random.default_rng(int(s)) for s in seeds]
        self._block = int(block)
        self._buffer = np.empty((self.n, 0))
        self._pos = 0

    def _take(self, k: int) -> np.ndarray:
        """The next ``k`` standard normals of every vehicle's stream, ``(n, k)``."""
        if self._pos + k > self._buffer.shape[1]:
            rest = self._buffer[:, self._pos :]
            size = max(self._block, k)
            fresh = np.stack([g.standard_normal(size) for g in self._generators])
            self._buffer = np.concatenate([rest, fresh], axis=1)
            self._pos = 0
        out = self._buffer[:, self._pos : self._pos + k]
        self._pos += k
        return out

    def standard_normal(self, size: int | tuple[int, ...]) -> np.ndarray:
        """Standard normals of shape ``size`` = ``(n, ...)``; row ``i`` from generator ``i``.

        Parameters
        ----------
        size : int or tuple of int
            The shape; its first dimension must be the number of vehicles.

        Returns
        -------
        ndarray
        """
        shape = (size,) if isinstance(size, int) else tuple(size)
        if not shape or shape[0] != self.n:
            raise ValueError(f"a per-vehicle draw needs the leading dimension {self.n}, got shape {shape}")
        k = int(np.prod(shape[1:], dtype=int))
        return self._take(k).reshape(shape)

    def normal(self, loc: float = 0.0, scale: float = 1.0, size: int | tuple[int, ...] = 1) -> np.ndarray:
        """``loc + scale · standard_normal(size)``, as :meth:`numpy.random.Generator.normal` computes it.

        Parameters
        ----------
        loc, scale : float
            Mean and standard deviation.
        size : int or tuple of int
            The shape, ``(n, ...)``.

        Returns
        -------
        ndarray
        """
        return loc + scale * self.standard_normal(size)
