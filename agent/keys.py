"""Every Zenoh key expression of flowswarm (an interface: ``docs/wire.md``).

``<prefix>`` defaults to ``flowswarm/<run-id>``.

====================================  =====================  ==============================
key                                   from -> to             payload (:mod:`agent.codec`)
====================================  =====================  ==============================
``<prefix>/world/fix/<k>``            world -> agent k       ``fix``
``<prefix>/agent/<k>/cmd``            agent k -> world       ``cmd``
``<prefix>/edge/<src>/<dst>``         agent src -> dst       ``edge``
``<prefix>/agent/<k>/state``          agent k -> anyone      ``state``
``<prefix>/world/truth``              world -> anyone        ``truth``
``<prefix>/world/control``            world -> everyone      ``control``
``<prefix>/world/run``                queryable of the world ``run`` (the reply)
``<prefix>/alive/<role>/<k>/<life>``  liveliness tokens      -- (ready to step)
``<prefix>/claim/agent/<k>/<life>``   liveliness tokens      -- (index taken)
====================================  =====================  ==============================

A liveliness token names the process's incarnation (``life``, 8 hex digits),
so two processes that claim one agent index are told apart. An agent holds
its ``claim`` token from the moment its run description agreed with the
world's, and its ``alive`` token once every route it sends on is up. No
other module builds or parses key strings.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from typing import cast

from agent.errors import ConfigError

_RUN_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
_PREFIX = re.compile(r"^[A-Za-z0-9_.-]+(/[A-Za-z0-9_.-]+)*$")


def default_prefix(run_id: str) -> str:
    """``flowswarm/<run-id>``; the run id is letters, digits, ``_ . -``."""
    if not _RUN_ID.match(run_id):
        raise ConfigError(
            f"run id {run_id!r} must be 1-64 letters, digits, '_', '.' or '-' "
            "(it becomes part of every Zenoh key)"
        )
    return f"flowswarm/{run_id}"


@dataclass(frozen=True)
class Keys:
    """The key expressions of one run under ``prefix``."""

    prefix: str

    def __post_init__(self) -> None:
        if not _PREFIX.match(self.prefix):
            raise ConfigError(
                f"key prefix {self.prefix!r} must be '/'-separated chunks of letters, digits, "
                "'_', '.' or '-' (no wildcards, no empty chunks)"
            )

    def fix(self, agent: int) -> str:
        return f"{self.prefix}/world/fix/{agent}"

    def command(self, agent: int) -> str:
        return f"{self.prefix}/agent/{agent}/cmd"

    def edge(self, source: int, destination: int) -> str:
        return f"{self.prefix}/edge/{source}/{destination}"

    def state(self, agent: int) -> str:
        return f"{self.prefix}/agent/{agent}/state"

    def snapshot(self, agent: int) -> str:
        """Agent ``agent``'s queryable: its filter's information, for one that rejoins."""
        return f"{self.prefix}/agent/{agent}/snapshot"

    @property
    def truth(self) -> str:
        return f"{self.prefix}/world/truth"

    @property
    def control(self) -> str:
        return f"{self.prefix}/world/control"

    @property
    def run(self) -> str:
        return f"{self.prefix}/world/run"

    def alive(self, role: str, index: int | str, life: int) -> str:
        return f"{self.prefix}/alive/{role}/{index}/{life:08x}"

    # -- patterns for subscribers -------------------------------------------------
    @property
    def all(self) -> str:
        return f"{self.prefix}/**"

    @property
    def all_commands(self) -> str:
        return f"{self.prefix}/agent/*/cmd"

    @property
    def all_states(self) -> str:
        return f"{self.prefix}/agent/*/state"

    def edges_to(self, destination: int) -> str:
        """Every edge key into ``destination`` (senders are checked on receipt)."""
        return f"{self.prefix}/edge/*/{destination}"

    def claim(self, index: int, life: int) -> str:
        return f"{self.prefix}/claim/agent/{index}/{life:08x}"

    @property
    def all_claims(self) -> str:
        return f"{self.prefix}/claim/agent/*/*"

    def claims_of(self, index: int) -> str:
        return f"{self.prefix}/claim/agent/{index}/*"

    def claim_lives(self, keys: Iterable[str]) -> dict[int, set[int]]:
        """``index -> lives`` of the claim tokens among ``keys``."""
        lives: dict[int, set[int]] = {}
        head = f"{self.prefix}/claim/agent/"
        for key in keys:
            if key.startswith(head):
                parts = key[len(head):].split("/")
                try:
                    index, life = _index(parts[0]), _life(parts[1])
                except (ValueError, IndexError):
                    continue
                lives.setdefault(index, set()).add(life)
        return lives

    def alive_role(self, role: str) -> str:
        return f"{self.prefix}/alive/{role}/*/*"

    def alive_index_pattern(self, role: str, index: int) -> str:
        return f"{self.prefix}/alive/{role}/{index}/*"

    # -- parsing ------------------------------------------------------------------
    def _tail(self, key: str) -> list[str] | None:
        head = self.prefix + "/"
        if not key.startswith(head):
            return None
        return key[len(head) :].split("/")

    def parse(self, key: str) -> tuple[str, tuple[int, ...]] | None:
        """``("edge", (src, dst))``, ``("cmd", (k,))``, ``("state", (k,))``, ``("fix", (k,))``,
        ``("snapshot", (k,))``, ``("truth", ())``, ``("control", ())``, ``("run", ())``,
        ``("alive", (k, life))``;
        ``None`` for anything else."""
        parts = self._tail(key)
        if parts is None:
            return None
        try:
            match parts:
                case ["edge", src, dst]:
                    return "edge", (_index(src), _index(dst))
                case ["agent", k, "cmd"]:
                    return "cmd", (_index(k),)
                case ["agent", k, "state"]:
                    return "state", (_index(k),)
                case ["agent", k, "snapshot"]:
                    return "snapshot", (_index(k),)
                case ["world", "fix", k]:
                    return "fix", (_index(k),)
                case ["world", "truth"]:
                    return "truth", ()
                case ["world", "control"]:
                    return "control", ()
                case ["world", "run"]:
                    return "run", ()
                case ["alive", _role, k, life]:
                    return "alive", (_index(k), _life(life))
        except ValueError:
            return None
        return None


    def alive_index(self, key: str, role: str = "agent") -> int | None:
        """The index in a liveliness token's key of ``role``, ``None`` if ``key`` is not one."""
        if not key.startswith(f"{self.prefix}/alive/{role}/"):
            return None
        parsed = self.parse(key)
        return parsed[1][0] if parsed is not None and parsed[0] == "alive" else None

    def alive_indices(self, keys: Iterable[str], role: str = "agent") -> set[int]:
        """Indices of the liveliness tokens of ``role`` among ``keys``."""
        return {i for i in (self.alive_index(key, role) for key in keys) if i is not None}

    def alive_lives(self, keys: Iterable[str], role: str = "agent") -> dict[int, set[int]]:
        """``index -> lives`` of the liveliness tokens of ``role`` among ``keys``."""
        lives: dict[int, set[int]] = {}
        for key in keys:
            if self.alive_index(key, role) is not None:  # (then its key parses)
                index, life = cast("tuple[str, tuple[int, ...]]", self.parse(key))[1]
                lives.setdefault(index, set()).add(life)
        return lives


def access_grants(prefix: str, role: str, index: int = 0) -> dict[str, list[str]]:
    """What a role may send into a peer under the access control of :mod:`agent.roles`:
    Zenoh message kind -> key expressions.

    ``role`` is ``world``, ``agent`` (agent ``index``) or ``watcher`` (a viewer or the
    demo's launcher: subscriptions only). ``prefix`` may hold a ``*`` chunk
    (``flowswarm/*``: any run id).
    """
    p = prefix
    watching = {"declare_liveliness_subscriber": [f"{p}/alive/**"],
                "liveliness_query": [f"{p}/alive/**"]}
    if role == "world":
        return {"put": [f"{p}/world/**"],
                "declare_subscriber": [f"{p}/agent/*/cmd", f"{p}/agent/*/state"],
                "declare_queryable": [f"{p}/world/run"], "reply": [f"{p}/world/run"],
                "liveliness_token": [f"{p}/alive/world/**"], **watching}
    if role == "watcher":
        return {"declare_subscriber": [f"{p}/world/truth", f"{p}/world/control",
                                       f"{p}/agent/*/state"],
                "query": [f"{p}/world/run"],
                "liveliness_token": [f"{p}/alive/viz/**"], **watching}
    if role != "agent":
        raise ValueError(f"role {role!r}: expected world, agent or watcher")
    k = index
    return {"put": [f"{p}/agent/{k}/**", f"{p}/edge/{k}/*"],
            "declare_subscriber": [f"{p}/world/fix/{k}", f"{p}/world/control",
                                   f"{p}/edge/*/{k}"],
            "query": [f"{p}/world/run", f"{p}/agent/*/snapshot"],
            "declare_queryable": [f"{p}/agent/{k}/snapshot"],
            "reply": [f"{p}/agent/{k}/snapshot"],
            "liveliness_token": [f"{p}/alive/agent/{k}/*", f"{p}/claim/agent/{k}/*"],
            "declare_liveliness_subscriber": [f"{p}/alive/**", f"{p}/claim/agent/{k}/*"],
            "liveliness_query": [f"{p}/alive/**", f"{p}/claim/agent/{k}/*"]}


def _index(text: str) -> int:
    if not text.isdigit() or len(text) > 6:
        raise ValueError(text)
    return int(text)


def _life(text: str) -> int:
    if len(text) != 8:
        raise ValueError(text)
    return int(text, 16)
