"""Communication graphs for the swarm (docs/method.md, sections 1 and 7).

Agent ``k`` *receives from* its in-neighbours ``N_k``. The graph Laplacian over
in-neighbours is

    (L z)_k = sum_{j in N_k} (z_k - z_j),      L = D_in - A,  A[k, j] = 1 iff j in N_k,

so a directed edge ``(src, dst)`` means "``src`` sends to ``dst``", i.e.
``src in N_dst``. PI average consensus needs the graph strongly connected (every
agent hears, at least indirectly, from every other) and balanced (in-degree equals
out-degree at every agent, so that ``1^T L = 0`` and the network mean is preserved).

A :class:`Digraph` checks its structure (ids, self loops, duplicates) when built;
connectivity and balance are checked by :meth:`Digraph.validate`, so that a bad
graph can still be built and inspected before it is refused.
"""

from __future__ import annotations

import json
import tomllib
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from topologies.errors import TopologyError
from topologies.sections import check_kind

FILE_FORMAT = "flowswarm-topology"
FILE_VERSION = 1
_FILE_KEYS = ("format", "version", "name", "agents", "edges")
_PAPER_OFFSETS = (-2, -1, 1, 2)


def _is_int(value: object) -> bool:
    # bool is an int subclass, but True as an agent id is surely a mistake
    return isinstance(value, int | np.integer) and not isinstance(value, bool)


@dataclass(frozen=True)
class Digraph:
    """A directed communication graph given by in-neighbour lists.

    Parameters
    ----------
    in_neighbours : tuple of tuples of int
        Entry ``k`` is ``N_k``, the agents that ``k`` receives from. Lists are
        accepted and stored as sorted tuples of ``int``.
    name : str
        Descriptive name used in error messages.

    Raises
    ------
    TopologyError
        If an id is not an int or is out of range, an agent lists itself (self
        loop) or lists a neighbour twice. Connectivity and balance are not checked
        here; call :meth:`validate`.
    """

    in_neighbours: tuple[tuple[int, ...], ...]
    name: str = "custom"

    def __post_init__(self) -> None:
        if isinstance(self.in_neighbours, str | bytes) or not isinstance(
            self.in_neighbours, Iterable
        ):
            raise TopologyError(
                f"topology {self.name!r}: in_neighbours must be a sequence of neighbour "
                f"lists (one per agent), got {type(self.in_neighbours).__name__}"
            )
        rows = [row for row in self.in_neighbours]
        n = len(rows)
        normalised = []
        for k, row in enumerate(rows):
            if isinstance(row, str | bytes) or not isinstance(row, Iterable):
                raise TopologyError(
                    f"topology {self.name!r}: in_neighbours[{k}] must be a list of agent "
                    f"ids, got {row!r}"
                )
            row = tuple(row)
            for j in row:
                if not _is_int(j):
                    raise TopologyError(
                        f"topology {self.name!r}: agent {k} lists neighbour {j!r} "
                        f"({type(j).__name__}); neighbour ids must be ints in 0..{n - 1}"
                    )
                if not 0 <= j < n:
                    raise TopologyError(
                        f"topology {self.name!r}: agent {k} lists neighbour {j}, but ids "
                        f"must be in 0..{n - 1} (n={n})"
                    )
                if j == k:
                    raise TopologyError(
                        f"topology {self.name!r}: agent {k} lists itself as an in-neighbour "
                        f"(self loop); remove {k} from in_neighbours[{k}]"
                    )
            ids = [int(j) for j in row]
            if len(set(ids)) != len(ids):
                dup = next(j for j in ids if ids.count(j) > 1)
                raise TopologyError(
                    f"topology {self.name!r}: agent {k} lists neighbour {dup} more than "
                    "once; list each in-neighbour once"
                )
            normalised.append(tuple(sorted(ids)))
        # frozen dataclass: store the canonical form through object.__setattr__
        object.__setattr__(self, "in_neighbours", tuple(normalised))

    @property
    def n(self) -> int:
        """Number of agents ``N``."""
        return len(self.in_neighbours)

    @property
    def out_neighbours(self) -> tuple[tuple[int, ...], ...]:
        """Entry ``k``: sorted tuple of the agents that ``k`` sends to."""
        out: list[list[int]] = [[] for _ in range(self.n)]
        for dst, row in enumerate(self.in_neighbours):
            for src in row:
                out[src].append(dst)
        return tuple(tuple(sorted(row)) for row in out)

    @property
    def edges(self) -> list[tuple[int, int]]:
        """Sorted list of ``(src, dst)`` pairs: ``src`` sends to ``dst`` (``src in N_dst``)."""
        return sorted((src, dst) for dst, row in enumerate(self.in_neighbours) for src in row)

    @property
    def in_degree(self) -> np.ndarray:
        """``|N_k|`` for every agent, int array of shape ``(n,)``."""
        return np.array([len(row) for row in self.in_neighbours], dtype=int)

    @property
    def out_degree(self) -> np.ndarray:
        """Number of agents each agent sends to, int array of shape ``(n,)``."""
        srcs = [src for row in self.in_neighbours for src in row]
        return np.bincount(np.array(srcs, dtype=int), minlength=self.n).astype(int)

    @property
    def max_in_degree(self) -> int:
        """Largest ``|N_k|`` (messages an agent receives per round)."""
        return int(self.in_degree.max()) if self.n else 0

    def laplacian(self) -> np.ndarray:
        """Laplacian over in-neighbours.

        ``(L z)_k = sum_{j in N_k} (z_k - z_j)``, i.e. ``L = D_in - A`` with
        ``A[k, j] = 1`` if ``j in N_k``. Rows always sum to zero (``L 1 = 0``);
        columns sum to zero (``1^T L = 0``) exactly when the graph is balanced.

        Returns
        -------
        L : float array of shape ``(n, n)``
        """
        L = np.zeros((self.n, self.n))
        for k, row in enumerate(self.in_neighbours):
            L[k, list(row)] = -1.0
            L[k, k] = float(len(row))
        return L

    def is_balanced(self) -> bool:
        """True if in-degree equals out-degree at every agent."""
        return bool(np.array_equal(self.in_degree, self.out_degree))

    def is_symmetric(self) -> bool:
        """True if ``j in N_k`` exactly when ``k in N_j`` (an undirected graph)."""
        return set(self.edges) == {(dst, src) for src, dst in self.edges}

    def _reach(self, start: int, forward: bool) -> list[bool]:
        # BFS along sends (forward) or along receives (backward)
        adjacency = self.out_neighbours if forward else self.in_neighbours
        seen = [False] * self.n
        seen[start] = True
        queue = deque([start])
        while queue:
            k = queue.popleft()
            for j in adjacency[k]:
                if not seen[j]:
                    seen[j] = True
                    queue.append(j)
        return seen

    def _unreachable_pair(self) -> tuple[int, int] | None:
        # (src, dst) with no path of messages from src to dst, or None
        if self.n == 0:
            return None
        forward = self._reach(0, forward=True)
        if not all(forward):
            return 0, forward.index(False)
        backward = self._reach(0, forward=False)
        if not all(backward):
            return backward.index(False), 0
        return None

    def is_strongly_connected(self) -> bool:
        """True if information from every agent reaches every other agent.

        Checked by breadth-first search from agent 0 along sends and along
        receives; both must reach all agents. An empty graph is not connected.
        """
        return self.n >= 1 and self._unreachable_pair() is None

    def algebraic_connectivity(self) -> float:
        """Algebraic connectivity of the Laplacian ``L``.

        For a symmetric graph: the second-smallest eigenvalue ``lambda_2`` of ``L``
        (Fiedler value; ``n`` for the complete graph on ``n`` nodes). For a directed
        graph ``L`` is not symmetric and its eigenvalues are complex: this returns
        the smallest real part among the eigenvalues of ``L`` other than the one
        zero eigenvalue of the consensus direction ``1`` (``L 1 = 0``). In both
        cases a graph that is not connected gives (about) 0, and ``n = 1`` gives 0.
        """
        if self.n <= 1:
            return 0.0
        L = self.laplacian()
        if self.is_symmetric():
            return float(np.linalg.eigvalsh(L)[1])
        eig = np.linalg.eigvals(L)
        # leave out exactly one eigenvalue: the one nearest 0 (the mode along 1)
        rest = np.delete(eig, np.argmin(np.abs(eig)))
        return float(rest.real.min())

    def validate(self) -> Digraph:
        """Check that the graph can carry PI average consensus.

        Returns
        -------
        self : Digraph
            Unchanged, so calls can be chained.

        Raises
        ------
        TopologyError
            If ``n < 1``, the structure is bad (ids, self loops, duplicates), the
            graph is not strongly connected (an unreachable pair is named) or it is
            not balanced (the first agent whose in-degree differs from its
            out-degree is named with both numbers).
        """
        if self.n < 1:
            raise TopologyError(
                f"topology {self.name!r} has no agents; a graph needs n >= 1 agents"
            )
        # re-run the structural checks in case the instance was altered behind our back
        Digraph(self.in_neighbours, self.name)
        pair = self._unreachable_pair()
        if pair is not None:
            src, dst = pair
            raise TopologyError(
                f"topology {self.name!r} (n={self.n}) is not strongly connected: no path "
                f"of messages leads from agent {src} to agent {dst}, so agent {dst} can "
                f"never learn agent {src}'s data; add edges so that every agent reaches "
                f"every other (e.g. a ring with offsets {_PAPER_OFFSETS})"
            )
        d_in, d_out = self.in_degree, self.out_degree
        bad = np.flatnonzero(d_in != d_out)
        if bad.size:
            k = int(bad[0])
            raise TopologyError(
                f"topology {self.name!r} (n={self.n}) is not balanced: agent {k} receives "
                f"from {d_in[k]} agents (in-degree) but sends to {d_out[k]} (out-degree); "
                "PI consensus keeps the network mean only when in-degree equals "
                "out-degree at every agent, so add or remove edges until they match "
                "(a symmetric graph is always balanced)"
            )
        return self


# ----------------------------------------------------------------------------- builders


def _check_n(n: object, what: str, minimum: int = 1) -> int:
    if not isinstance(n, int | np.integer) or not _is_int(n) or int(n) < minimum:
        raise TopologyError(f"{what}: number of agents n must be an int >= {minimum}, got {n!r}")
    return int(n)


def paper_offsets(n: int) -> tuple[int, ...]:
    """The note's ring offsets ``(-2, -1, 1, 2)`` for ``n`` agents, kept distinct mod ``n``.

    With ``n < 5`` two of them name the same neighbour (or the agent itself),
    so the ring keeps one offset per neighbour: ``n = 4`` gives ``(-1, 1, 2)``,
    ``n = 3`` ``(-1, 1)``, ``n = 2`` ``(1,)``, ``n = 1`` none.
    """
    kept: dict[int, int] = {}
    for offset in sorted(_PAPER_OFFSETS, key=lambda o: (abs(o), -o)):
        residue = offset % n if n else 0
        if residue and residue not in kept:
            kept[residue] = offset
    return tuple(sorted(kept.values()))


def ring(n: int, offsets: Sequence[int] = _PAPER_OFFSETS) -> Digraph:
    """Circulant ring: agent ``k`` receives from ``(k + o) mod n`` for each offset ``o``.

    The default offsets ``(-2, -1, 1, 2)`` give the paper's symmetric graph
    (``N_k = {k-2, k-1, k+1, k+2} mod n``). Every circulant graph is balanced; it
    is strongly connected when ``gcd(offsets, n) = 1`` (checked by ``validate``).

    Raises
    ------
    TopologyError
        If an offset is 0 mod ``n`` (self loop) or two offsets coincide mod ``n``
        (duplicate neighbour); the message suggests offsets that work.
    """
    name = f"ring(n={n}, offsets={tuple(offsets)})" if _is_int(n) else "ring"
    n = _check_n(n, name)
    offsets = tuple(offsets)
    if not offsets or not all(_is_int(o) for o in offsets):
        raise TopologyError(f"{name}: offsets must be a non-empty list of ints, got {offsets!r}")
    # a working suggestion: smallest |o| first, one offset per non-zero residue
    keep: dict[int, int] = {}
    for o in sorted(offsets, key=lambda o: (abs(o), o)):
        if o % n and o % n not in keep:
            keep[o % n] = int(o)
    suggestion = tuple(sorted(keep.values()))
    hint = f"; use offsets {suggestion}" if suggestion else "; n=1 has no neighbours, use n >= 2"
    seen: dict[int, int] = {}
    for o in offsets:
        r = o % n
        if r == 0:
            raise TopologyError(
                f"{name}: offset {o} is 0 mod {n}, so every agent would receive from "
                f"itself (self loop){hint}"
            )
        if r in seen:
            raise TopologyError(
                f"{name}: offsets {seen[r]} and {o} are equal mod {n} (both mean agent "
                f"k{r:+d} mod {n}), which would list the same neighbour twice{hint}"
            )
        seen[r] = int(o)
    rows = tuple(tuple((k + o) % n for o in offsets) for k in range(n))
    return Digraph(rows, name=f"ring(n={n}, offsets={tuple(int(o) for o in offsets)})")


def directed_ring(n: int, hops: int = 1) -> Digraph:
    """Directed ring: agent ``k`` receives from ``k-1, ..., k-hops`` (mod ``n``).

    Balanced and strongly connected, but not symmetric: with ``K_P = K_I`` the PI
    consensus on it is unstable (docs/method.md, section 7).
    """
    name = f"directed_ring(n={n}, hops={hops})"
    n = _check_n(n, name, minimum=2)
    if not _is_int(hops) or not 1 <= hops <= n - 1:
        raise TopologyError(f"{name}: hops must be an int in 1..{n - 1} (n - 1), got {hops!r}")
    return replace(ring(n, tuple(range(-1, -int(hops) - 1, -1))), name=name)


def complete(n: int) -> Digraph:
    """Complete graph: every agent receives from every other agent."""
    name = f"complete(n={n})"
    n = _check_n(n, name)
    return Digraph(tuple(tuple(j for j in range(n) if j != k) for k in range(n)), name=name)


def random_balanced(n: int, degree: int, seed: int) -> Digraph:
    """Random balanced, strongly connected digraph; every agent has in- and out-degree ``degree``.

    The graph is the union of ``degree`` random directed Hamiltonian cycles with no
    edge in common (each cycle adds one in- and one out-edge at every agent, so the
    union is balanced; any one cycle makes it strongly connected). Cycles are drawn
    with ``numpy.random.default_rng(seed)`` and redrawn on a clash, so the result is
    deterministic for a seed. ``degree = n - 1`` gives the complete graph (the
    complete digraph on 4 or 6 nodes has no decomposition into Hamiltonian cycles).
    If the cycles keep clashing (``degree`` close to ``n - 1``) the fallback is a
    randomly relabelled circulant with offset 1 and ``degree - 1`` random others,
    which is also balanced and strongly connected.

    Raises
    ------
    TopologyError
        If ``degree`` is not in ``1..n-1``.
    """
    name = f"random_balanced(n={n}, degree={degree}, seed={seed})"
    n = _check_n(n, name, minimum=2)
    if not _is_int(degree) or not 1 <= degree <= n - 1:
        raise TopologyError(
            f"{name}: degree must be an int in 1..{n - 1} (n - 1) for n={n}, got {degree!r}"
        )
    if not _is_int(seed) or seed < 0:
        raise TopologyError(f"{name}: seed must be a non-negative int, got {seed!r}")
    degree = int(degree)
    if degree == n - 1:
        return replace(complete(n), name=name)
    rng = np.random.default_rng(int(seed))
    for _restart in range(20):
        edges: set[tuple[int, int]] = set()
        for _cycle in range(degree):
            for _attempt in range(200):
                order = rng.permutation(n)
                cycle = {(int(order[i]), int(order[(i + 1) % n])) for i in range(n)}
                if not cycle & edges:
                    edges |= cycle
                    break
            else:
                break  # this cycle keeps clashing: restart from no edges
        if len(edges) == n * degree:
            return from_edges(n, sorted(edges), name=name)
    # dense case: relabelled circulant, offset 1 keeps it strongly connected
    others = rng.choice(np.arange(2, n), size=degree - 1, replace=False)
    offsets = [1, *(int(o) for o in others)]
    label = rng.permutation(n)
    edges = {(int(label[(k + o) % n]), int(label[k])) for k in range(n) for o in offsets}
    return from_edges(n, sorted(edges), name=name)


def from_edges(n: int, edges: Iterable[Sequence[int]], name: str = "custom") -> Digraph:
    """Graph from ``(src, dst)`` pairs, each meaning "``src`` sends to ``dst``".

    Raises
    ------
    TopologyError
        If an edge is not a pair of ints in ``0..n-1``, is a self loop or repeats.
    """
    n = _check_n(n, f"topology {name!r}", minimum=0)
    rows: list[list[int]] = [[] for _ in range(n)]
    seen: set[tuple[int, int]] = set()
    for i, edge in enumerate(edges):
        pair = tuple(edge) if isinstance(edge, Sequence) and not isinstance(edge, str) else None
        if pair is None or len(pair) != 2 or not all(_is_int(v) for v in pair):
            raise TopologyError(
                f"topology {name!r}: edge {i} is {edge!r}; each edge must be a pair "
                "[src, dst] of agent ids (src sends to dst)"
            )
        src, dst = int(pair[0]), int(pair[1])
        if not (0 <= src < n and 0 <= dst < n):
            raise TopologyError(
                f"topology {name!r}: edge {i} is [{src}, {dst}], but agent ids must be in "
                f"0..{n - 1} (n={n})"
            )
        if src == dst:
            raise TopologyError(
                f"topology {name!r}: edge {i} is [{src}, {dst}], a self loop; remove it"
            )
        if (src, dst) in seen:
            raise TopologyError(
                f"topology {name!r}: edge [{src}, {dst}] appears more than once; list each "
                "edge once"
            )
        seen.add((src, dst))
        rows[dst].append(src)
    return Digraph(tuple(tuple(row) for row in rows), name=name)


# ----------------------------------------------------------------------------- files


def save(graph: Digraph, path: str | Path) -> None:
    """Write ``graph`` as a JSON topology file.

    Format: ``{"format": "flowswarm-topology", "version": 1, "name": ...,
    "agents": n, "edges": [[src, dst], ...]}`` with one edge per line.

    Raises
    ------
    TopologyError
        If ``path`` ends in ``.toml`` (only JSON is written) or cannot be written.
    """
    path = Path(path)
    if path.suffix.lower() == ".toml":
        raise TopologyError(
            f"topology file {path}: save writes JSON only; use a .json path (TOML files "
            "with the same keys can be read by load)"
        )
    header = {"format": FILE_FORMAT, "version": FILE_VERSION, "name": graph.name}
    lines = [f"  {json.dumps(k)}: {json.dumps(v)}," for k, v in header.items()]
    lines.append(f'  "agents": {graph.n},')
    edge_lines = ",\n".join(f"    [{src}, {dst}]" for src, dst in graph.edges)
    lines.append('  "edges": [\n' + edge_lines + "\n  ]" if edge_lines else '  "edges": []')
    try:
        path.write_text("{\n" + "\n".join(lines) + "\n}\n", encoding="utf-8")
    except OSError as exc:
        raise TopologyError(f"topology file {path}: cannot write it ({exc})") from exc


def load(path: str | Path) -> Digraph:
    """Read a topology file written by :func:`save` (JSON) or a TOML file with the same keys.

    Keys: ``format`` (must be ``"flowswarm-topology"``), ``version`` (1), ``agents``
    (n >= 1), ``edges`` (list of ``[src, dst]``, src sends to dst) and optionally
    ``name`` (default: the file stem). A file ending in ``.toml`` is read as TOML,
    anything else as JSON. The structure is checked; connectivity and balance are
    left to :meth:`Digraph.validate` (``build`` calls it).

    Raises
    ------
    TopologyError
        Naming the file and the problem: unreadable, unparsable, unknown or missing
        keys, wrong format/version, bad ``agents`` or bad edges.
    """
    path = Path(path)

    def fail(problem: str) -> TopologyError:
        return TopologyError(f"topology file {path}: {problem}")

    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise fail(f"cannot read it ({exc.strerror or exc})") from exc
    try:
        if path.suffix.lower() == ".toml":
            data: Any = tomllib.loads(raw.decode("utf-8"))
        else:
            data = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        kind = "TOML" if path.suffix.lower() == ".toml" else "JSON"
        raise fail(f"is not valid {kind} ({exc})") from exc
    if not isinstance(data, Mapping):
        raise fail(f"top level must be a table/object, got {type(data).__name__}")
    unknown = sorted(set(data) - set(_FILE_KEYS))
    if unknown:
        raise fail(f"unknown key(s) {unknown}; accepted keys are {list(_FILE_KEYS)}")
    missing = [k for k in ("format", "version", "agents", "edges") if k not in data]
    if missing:
        raise fail(
            f"missing key(s) {missing}; a topology file needs format, version, agents and edges"
        )
    if data["format"] != FILE_FORMAT:
        raise fail(f"format is {data['format']!r}, expected {FILE_FORMAT!r}")
    if not _is_int(data["version"]) or data["version"] != FILE_VERSION:
        raise fail(f"version is {data['version']!r}, but only version {FILE_VERSION} is known")
    agents = data["agents"]
    if not _is_int(agents) or agents < 1:
        raise fail(f"agents must be an int >= 1, got {agents!r}")
    name = data.get("name", path.stem)
    if not isinstance(name, str):
        raise fail(f"name must be a string, got {name!r}")
    edges = data["edges"]
    if not isinstance(edges, list):
        raise fail(f"edges must be a list of [src, dst] pairs, got {type(edges).__name__}")
    try:
        return from_edges(int(agents), edges, name=name)
    except TopologyError as exc:
        raise fail(str(exc)) from exc


# ----------------------------------------------------------------------------- run files

_KINDS: dict[str, dict[str, bool]] = {
    # kind -> {key: required}
    "ring": {"offsets": False},
    "directed_ring": {"hops": False},
    "complete": {},
    "random_balanced": {"degree": True, "seed": False},
    "file": {"path": True},
}
_SHORTHANDS = ("ring", "directed_ring", "complete")


def build(spec: Mapping[str, Any] | str, n: int, base_dir: str | Path | None = None) -> Digraph:
    """Build and validate the graph described by a run-file section.

    Parameters
    ----------
    spec : dict or str
        ``{"kind": "ring", "offsets": [-2, -1, 1, 2]}``, ``{"kind": "directed_ring",
        "hops": 1}``, ``{"kind": "complete"}``, ``{"kind": "random_balanced",
        "degree": 3, "seed": 7}`` (seed defaults to 0) or ``{"kind": "file", "path":
        "..."}``; or a shorthand string ``"ring"``, ``"directed_ring"``, ``"complete"``
        (default parameters).
    n : int
        Number of agents; a file must declare the same number.
    base_dir : path, optional
        Directory that a relative ``path`` is taken from (e.g. the run file's own).

    Returns
    -------
    Digraph
        Already passed :meth:`Digraph.validate` (balanced, strongly connected).

    Raises
    ------
    TopologyError
        Unknown kind or key (the accepted ones are listed), bad values, or a graph
        that fails validation.
    """
    if isinstance(spec, str):
        if spec not in _SHORTHANDS:
            raise TopologyError(
                f"topology {spec!r} is not a known shorthand; accepted shorthands are "
                f"{list(_SHORTHANDS)}, or a table with kind one of {list(_KINDS)}"
            )
        spec = {"kind": spec}
    if not isinstance(spec, Mapping):
        raise TopologyError(
            f"topology must be a string or a table with a 'kind' key, got {type(spec).__name__}"
        )
    kind = check_kind(spec, _KINDS, "topology", TopologyError)
    accepted = _KINDS[kind]
    missing = [key for key, required in accepted.items() if required and key not in spec]
    if missing:
        raise TopologyError(f"topology kind {kind!r} needs key(s) {missing}")
    n = _check_n(n, f"topology {kind!r}")

    if kind == "ring" and n == 1 and "offsets" not in spec:
        return Digraph(((),), name="ring(n=1)").validate()  # one agent: no one to hear
    if kind == "ring":
        offsets = spec.get("offsets", paper_offsets(n))
        if isinstance(offsets, str) or not isinstance(offsets, Sequence):
            raise TopologyError(f"topology 'ring': offsets must be a list of ints, got {offsets!r}")
        graph = ring(n, tuple(offsets))
    elif kind == "directed_ring":
        graph = directed_ring(n, spec.get("hops", 1))
    elif kind == "complete":
        graph = complete(n)
    elif kind == "random_balanced":
        graph = random_balanced(n, spec["degree"], spec.get("seed", 0))
    else:
        raw = spec["path"]
        if not isinstance(raw, str | Path):
            raise TopologyError(f"topology 'file': path must be a string, got {raw!r}")
        path = Path(raw)
        if base_dir is not None and not path.is_absolute():
            path = Path(base_dir) / path
        graph = load(path)
        if graph.n != n:
            raise TopologyError(
                f"topology file {path}: declares {graph.n} agents but the run has n={n}; "
                "make the two agree"
            )
        try:
            return graph.validate()
        except TopologyError as exc:
            raise TopologyError(f"topology file {path}: {exc}") from exc
    return graph.validate()
