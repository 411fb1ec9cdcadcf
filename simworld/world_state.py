"""What the world hears from the agents: commands, states, liveliness."""

from __future__ import annotations

import logging

import numpy as np

from agent.codec import CommandMessage, StateMessage
from agent.incidents import Incidents
from agent.peer import Peer
from agent.spec import RunSpec
from simworld.acknowledged import acknowledged_steps

log = logging.getLogger("flowswarm.world")


#: Bins of :attr:`WorldState.command_age`.
COMMAND_AGE_BINS = 64


class WorldState:
    """The agents' side of the run as the world sees it.

    ``commands`` are the newest turn rates (the last one is held when none
    came); ``responsive`` marks agents the world waits for (cleared when an
    agent's token goes away, set by its next command, so one that lost a fix
    or rejoined is waited for again once it answers); ``left`` marks agents
    whose token went away mid-run (a process taking their fixes now is a new
    life, and its fixes say so).
    """

    def __init__(self, spec: RunSpec) -> None:
        n = spec.agents
        self.spec = spec
        self.peer: Peer | None = None
        self.commands = np.zeros(n)
        self.command_step = np.full(n, -1)
        self.responsive = np.ones(n, dtype=bool)
        self.left = np.zeros(n, dtype=bool)
        self.current_step = 0
        self.running = False
        self.agent_counters: dict[int, dict] = {}
        self.final_states: set[int] = set()
        self.latest_states: dict[int, StateMessage] = {}
        self.states: dict[int, dict[int, StateMessage]] = {}
        #: realtime: how many steps old the command the world applied was, counted per
        #: agent and step (the last bin: that many or more)
        self.command_age = np.zeros(COMMAND_AGE_BINS, dtype=np.int64)
        self.incidents = Incidents()
        #: agents with a token that stopped answering (an incident each time they do)
        self.stalled = np.zeros(n, dtype=bool)
        #: the step each agent's token last came back (a rejoining agent is not stalled)
        self.back_since = np.zeros(n, dtype=np.int64)
        #: realtime: agents whose newest command is older than ``QUIET_SECONDS`` (the loop
        #: sets it): not members until they answer again
        self.quiet = np.zeros(n, dtype=bool)
        #: this world's life (its liveliness token), to tell another world on the run id
        self.life = -1
        self.rivals: set[int] = set()
        #: the membership every fix announces: agents without a token, and since when
        self.gone: frozenset[int] = frozenset()
        self.epoch = 0
        #: flooding: step -> the agents that said they measured it (taken by the world loop)
        self.acknowledged: dict[int, np.ndarray] = {}

    def _known(self, agent: int, kind: str) -> bool:
        if 0 <= agent < self.spec.agents:
            return True
        self.peer.reject("sender", f"{kind} from agent {agent}, not in this run")
        return False

    def on_command(self, message: CommandMessage, ids: tuple[int, ...]) -> None:
        agent, step = message.sender, message.step
        if not self._known(agent, "cmd"):
            return
        self.peer.counters["received"] += 1
        if step > self.current_step:
            self.peer.reject("future", f"cmd of agent {agent} for step {step} at step "
                                       f"{self.current_step}")
        elif step <= self.command_step[agent]:
            self.peer.reject("stale", f"command of agent {agent} for old step {step}")
        else:
            self.commands[agent] = message.u
            self.command_step[agent] = step
            self.responsive[agent] = True
            self._acknowledge(agent, step, message.measured, message.earlier)
            if self.stalled[agent]:
                self.stalled[agent] = False
                self.incidents.add("back", self.current_step, "answers again", agent)

    def on_state(self, message: StateMessage, ids: tuple[int, ...]) -> None:
        agent = message.sender
        if not self._known(agent, "state"):
            return
        self.peer.counters["received"] += 1
        if message.step > self.current_step:
            self.peer.reject("future", f"state of agent {agent} for step {message.step}")
            return
        self.agent_counters[agent] = message.counters
        self.latest_states[agent] = message
        if message.final:
            self.final_states.add(agent)
            self._acknowledge(agent, message.step, message.measured, message.earlier)
        else:
            self.states.setdefault(message.step, {})[agent] = message

    def _acknowledge(self, agent: int, step: int, measured: int | None,
                     earlier: tuple[int, ...]) -> None:
        """The steps an agent's command (or final state) says it measured."""
        if measured is None:
            return
        for named in acknowledged_steps(step, measured, earlier):
            if 0 <= named <= self.current_step:
                self.acknowledged.setdefault(named, np.zeros(self.spec.agents, bool))[
                    agent] = True

    def note_command_age(self, step: int) -> None:
        """Count how old each live agent's command is when the world applies it."""
        have = (self.command_step >= 0) & self.live_agents()
        ages = np.minimum(step - self.command_step[have], COMMAND_AGE_BINS - 1)
        self.command_age += np.bincount(ages, minlength=COMMAND_AGE_BINS)

    def live_agents(self) -> np.ndarray:
        """Which agents hold a liveliness token now (bool per agent)."""
        live = np.zeros(self.spec.agents, dtype=bool)
        keys, inbox = self.peer.keys, self.peer.inbox
        indices = [i for i in keys.alive_indices(inbox.alive()) if i < len(live)]
        live[indices] = True
        return live

    def start(self) -> None:
        """The run begins: the joins so far are not news (another world's token is)."""
        self.note_join_changes()
        self.running = True

    def note_liveliness(self) -> None:
        for key, alive in self.peer.inbox.liveliness_changes():
            self._note_world(key)
            agent = self.peer.keys.alive_index(key)
            if agent is None or not self.running or agent >= self.spec.agents:
                continue
            log.warning("agent %d %s", agent,
                        "joined again" if alive else "is gone (liveliness token dropped)")
            self.peer.counters["agent_rejoined" if alive else "agent_lost"] += 1
            self.incidents.add("back" if alive else "gone", self.current_step,
                               "its liveliness token is back" if alive else
                               "its liveliness token went away", agent)
            if not alive:
                self.left[agent] = True
                self.responsive[agent] = False
                self.stalled[agent] = False
            else:
                self.back_since[agent] = self.current_step

    def note_membership(self, step: int) -> None:
        """A new membership (an agent gone, or back) starts a new epoch at this step: every
        agent re-bases its consensus there (``docs/method.md``, section 7d)."""
        # a member takes part: it holds a token and answers. One whose token is back but
        # that has not commanded yet (still catching up), that stalled or (realtime) went
        # quiet is not counted, or the others would scale the network mean by agents that
        # are not in it
        members = self.live_agents() & self.responsive & ~self.stalled & ~self.quiet
        gone = frozenset(int(k) for k in np.flatnonzero(~members))
        if gone == self.gone:
            return
        self.gone, self.epoch = gone, step
        if self.spec.method.shares_measurements:
            return  # flooding holds measurements, not a consensus state: nothing to re-base
        members = sorted(set(range(self.spec.agents)) - gone)
        self.incidents.add("rebased", step, f"consensus re-based on agents {members}")

    def note_stalled(self, agents, how: str) -> None:
        """Agents with a token whose commands stopped coming: an incident each, once."""
        for agent in agents:
            if not self.stalled[agent]:
                self.stalled[agent] = True
                self.incidents.add("stalled", self.current_step, how, int(agent))

    def rival_worlds(self) -> set[int]:
        """Lives of other worlds' tokens seen on this run id, now or earlier (one that came
        and went while this world waited still took its agents)."""
        lives = self.peer.keys.alive_lives(self.peer.inbox.alive(), role="world")
        self.rivals.update(*lives.values())
        self.rivals.discard(self.life)
        return set(self.rivals)

    def _note_world(self, key: str) -> None:
        if self.peer.keys.alive_index(key, role="world") is not None:
            life = self.peer.keys.parse(key)[1][1]
            if life != self.life:
                self.rivals.add(life)

    def note_join_changes(self) -> None:
        """While waiting for the agents: only other worlds' tokens are news."""
        for key, _ in self.peer.inbox.liveliness_changes():
            self._note_world(key)
