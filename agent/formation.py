"""Formation laws: which centre offset ``P c`` each agent steers on (docs/method.md, section 3).

The steering law (:mod:`agent.steering`) turns an offset into a turn rate,
``nu = omega0 (s + K <P c, e^{i gamma}>)``; a formation law says what ``P c`` is and
what it needs of the graph. Each is an object with the same small interface, as
the consensus methods are (:mod:`agent.consensus`); :data:`LAWS` registers them by
their ``formation.law`` name.

- ``laplacian``: ``(L c)_k = deg_k c_k - sum_{j in N_k} c_j`` over the in-neighbours'
  centres; its Lyapunov argument needs a symmetric graph.
- ``all_to_all``: ``c_k - mean(c)``, the note's law, from every centre (the
  complete graph: ``(L c)_k / N``).
- ``consensus``: ``c_k - cbar_k``, with ``cbar_k`` this agent's consensus estimate
  of the mean centre, which rides in the consensus as two more channels (any
  strongly connected graph).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np

from agent.arrays import ComplexArray, FloatArray
from agent.errors import ConfigError
from topologies.graph import Digraph

__all__ = ["LAWS", "FormationLaw", "build_law"]


class FormationLaw(Protocol):
    """What the step driver needs of a formation law."""

    @property
    def name(self) -> str:
        """The name in ``formation.law``."""
        ...

    @property
    def carries_centre(self) -> bool:
        """Whether the mean centre rides in the consensus (two more channels, ``x, y``)."""
        ...

    def offset(self, centre: ComplexArray, neighbour_centre_sum: ComplexArray,
               in_degree: FloatArray, mean_centre: ComplexArray | None) -> ComplexArray:
        """``P c`` of every agent (A,), complex."""
        ...

    def check(self, graph: Digraph) -> None:
        """Refuse a graph the law cannot steer on (``ConfigError`` naming what to use)."""
        ...


def laplacian_offset(centre: ComplexArray, neighbour_centre_sum: ComplexArray,
                     in_degree: FloatArray) -> ComplexArray:
    """``(L c)_k = deg_k c_k - sum_{j in N_k} c_j``."""
    offset: ComplexArray = np.asarray(in_degree, dtype=float) * centre - neighbour_centre_sum
    return offset


@dataclass(frozen=True)
class LaplacianLaw:
    name: ClassVar[str] = "laplacian"
    carries_centre: ClassVar[bool] = False

    def offset(self, centre: ComplexArray, neighbour_centre_sum: ComplexArray,
               in_degree: FloatArray, mean_centre: ComplexArray | None) -> ComplexArray:
        return laplacian_offset(centre, neighbour_centre_sum, in_degree)

    def check(self, graph: Digraph) -> None:
        if not graph.is_symmetric():
            raise ConfigError(
                f"formation.law = laplacian needs a symmetric graph (its Lyapunov argument "
                f"does), and {graph.name} is directed: use law = consensus, or a symmetric "
                "topology such as ring offsets [-2, -1, 1, 2]")


@dataclass(frozen=True)
class AllToAllLaw:
    name: ClassVar[str] = "all_to_all"
    carries_centre: ClassVar[bool] = False

    def offset(self, centre: ComplexArray, neighbour_centre_sum: ComplexArray,
               in_degree: FloatArray, mean_centre: ComplexArray | None) -> ComplexArray:
        # on the complete graph (L c)_k = N (c_k - mean c)
        degree = np.asarray(in_degree, dtype=float)
        scaled: ComplexArray = laplacian_offset(centre, neighbour_centre_sum,
                                                degree) / (degree + 1.0)
        return scaled

    def check(self, graph: Digraph) -> None:
        if any(len(n) != graph.n - 1 for n in graph.in_neighbours):
            raise ConfigError(
                "formation.law = all_to_all needs every centre at every agent: use "
                "topology.kind = complete, or law = laplacian / consensus")


@dataclass(frozen=True)
class ConsensusLaw:
    name: ClassVar[str] = "consensus"
    carries_centre: ClassVar[bool] = True

    def offset(self, centre: ComplexArray, neighbour_centre_sum: ComplexArray,
               in_degree: FloatArray, mean_centre: ComplexArray | None) -> ComplexArray:
        if mean_centre is None:
            raise ValueError("the consensus law steers on the consensus' mean centre")
        offset: ComplexArray = centre - mean_centre
        return offset

    def check(self, graph: Digraph) -> None:
        return None  # any strongly connected graph (the graph builder checks that)


#: every formation law by its ``formation.law`` name
_ALL: tuple[FormationLaw, ...] = (LaplacianLaw(), AllToAllLaw(), ConsensusLaw())
LAWS: dict[str, FormationLaw] = {law.name: law for law in _ALL}


def build_law(name: str) -> FormationLaw:
    """The law named ``name``, or ``ConfigError`` naming the laws there are."""
    if name not in LAWS:
        raise ConfigError(f"unknown formation law {name!r}; expected one of {tuple(LAWS)}")
    return LAWS[name]
