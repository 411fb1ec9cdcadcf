"""Communication graphs and PI-consensus stability checks (docs/method.md, sections 1 and 7).

``graph`` builds, validates, loads and saves directed communication graphs
(``Digraph``: agent ``k`` receives from its in-neighbours ``N_k``); ``stability``
checks that PI average consensus with given gains and Euler sub-step converges on
a graph, leaving out the neutral sum-of-eta mode, and says what to change if not.
"""

from topologies.graph import (
    Digraph,
    build,
    complete,
    directed_ring,
    from_edges,
    load,
    random_balanced,
    ring,
    save,
)
from topologies.stability import (
    check_stability,
    continuous_matrix,
    largest_stable_substep,
    max_real_part,
    round_matrix,
    spectral_radius,
)

__all__ = [
    "Digraph",
    "build",
    "check_stability",
    "complete",
    "continuous_matrix",
    "directed_ring",
    "from_edges",
    "largest_stable_substep",
    "load",
    "max_real_part",
    "random_balanced",
    "ring",
    "round_matrix",
    "save",
    "spectral_radius",
]
