"""DRQN: the paper's deep-RL baseline (§5.3; docs/spec.md §4 `drqn`).

The network. An LSTM reads the history one symbol at a time: the six actions, the task
marker (6) as a step of its own, and a start symbol (7) that is fed at the start of every
history, so that the empty history has a state of its own. The symbol's embedding goes
through one LSTM layer and a linear head gives the six action values. The LSTM state is
carried from step to step, never recomputed from the start: a step feeds its action (and the
marker when it completed a task); a crash clears the history to its markers, so the state is
reset to zero and the start symbol and the markers are fed again.

Acting in `envs` environments at once (`asmq.drqn_lanes`, compiled): every lane has
its own world state, history and LSTM state, and one compiled call steps them all, tick by
tick, with a float32 copy of the online network refreshed after every update. Q(s, .) in
the records is that copy's, the network before the next update.

Episodes. The trainer takes one finished episode at a time (start_episode, run_block,
finish_episode): the lanes run until one ends, and its records, kept in the lane's own
buffer, are handed over; episodes are numbered in the order they end (lanes ending on the
same tick in lane order). A lane starts its next episode when the trainer asks for the next
learning episode, and only while fewer than `config.episodes` have been started, so every
step the learner takes is in the records. The exploration schedule is read when an episode
starts, by how many started before it. A greedy episode runs alone in a lane of its own
(frozen network, no exploration, no replay, tie-breaks from `greedy_seed`), stopped like the
tabular learners' after `learner.greedy_task_budget` steps on one task.

Learning (DQN on replayed history segments, R2D2's stored state; `asmq.drqn_replay`).
After every `train_every` learning steps (summed over the lanes), one Adam update on `batch`
segments drawn uniformly: both networks start from the stored state and run the segment's
ticks (the target network one tick further); the Huber loss is on
r + bootstrap * max_a Q_target(s', a), s' being the output of the next tick (a bootstrapped
step always feeds exactly one symbol). The replay ratio is 1 / train_every updates per
environment step, or batch * segment / train_every replayed ticks. The target network is a
copy of the online one, renewed every `target_every` updates.

Random streams: the networks' initial weights from `torch.manual_seed(seed)` (in a forked
stream, so torch's global state is left alone); acting (exploration and tie-breaks) from a
SplitMix64 stream and replay draws from a numpy generator, both seeded with the run's seed.
On the CPU the same config and seed give the same run (torch's CPU kernels are deterministic
for a fixed thread count, `learner.drqn.threads`); CUDA runs are not guaranteed bit-exact.

Checkpoints are taken between episodes and hold the lanes in flight whole: their world and
LSTM states, keys, counters, the records of their episodes so far (not yet handed over),
and the lanes that ended and wait to be handed over, so a resumed run steps exactly as an
uninterrupted one.

Records: the step rows of `asmq.records.STEP_DTYPE` with the compiled learners' meaning;
there is no history tree (node = -1, `history_nodes` = 0) and no temporary table (t1, t2
NaN; ene_size, pos_size 0); the similarity keys are still computed from the history, so the
evaluator and the figures treat every learner alike.
"""

from __future__ import annotations

import io
import time
from collections import deque

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from asmq import drqn_lanes
from asmq.config import RunConfig
from asmq.dataset import Dataset, generate_dataset
from asmq.drqn_lanes import START, Lanes
from asmq.drqn_replay import Replay
from asmq.env import PlantProtectionEnv
from asmq.errors import ConfigError
from asmq.learners.base import Learner, LearnerSummary, greedy_seed
from asmq.records import STEP_DTYPE, empty_records
from asmq.rng import new_state

__all__ = ["START", "DRQNLearner", "QNetwork", "resolve_device"]

N_SYMBOLS = 8  # f b l r p e, the task marker, the start symbol
N_ACTIONS = 6
STATE_FORMAT = "asmq-drqn-2"
_ALL = 1 << 62  # "no step limit" for a greedy lane


def resolve_device(name: str) -> torch.device:
    """The torch device for `learner.drqn.device`: cpu, cuda (which must be there) or auto
    (CUDA when available)."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("learner.drqn.device is cuda, but torch sees no CUDA device "
                          "(device=auto takes CUDA only when there is one)")
    return torch.device(name)


class QNetwork(nn.Module):
    """Embedding -> one LSTM layer -> six action values, for every tick of a sequence."""

    def __init__(self, embedding: int, hidden: int):
        super().__init__()
        self.embed = nn.Embedding(N_SYMBOLS, embedding)
        self.lstm = nn.LSTM(embedding, hidden, batch_first=True)
        self.head = nn.Linear(hidden, N_ACTIONS)

    def forward(self, symbols: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor]):
        """symbols [B, T] (long), state (h, c) each [1, B, H] -> Q [B, T, 6]."""
        out, _ = self.lstm(self.embed(symbols), state)
        return self.head(out)


class DRQNLearner(Learner):
    """The DRQN learner behind `asmq.learners.base.Learner`'s interface (blocks of step records)."""

    def __init__(self, config: RunConfig, dataset: Dataset | None = None):
        self.config = config
        self.hp = hp = config.learner.drqn
        self.dataset = dataset if dataset is not None else generate_dataset(config)
        PlantProtectionEnv(  # the check that every task can be done on one charge
            self.dataset.tasks,
            self.dataset.battery_actions,
            self.dataset.reserve_actions,
            config.env.max_steps,
        )
        self.world = self.dataset.arrays()
        if hp.threads:
            torch.set_num_threads(hp.threads)
        self.device = resolve_device(hp.device)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            self.online = QNetwork(hp.embedding, hp.hidden)
        self.target = QNetwork(hp.embedding, hp.hidden)
        self.target.load_state_dict(self.online.state_dict())
        self.online.to(self.device)
        self.target.to(self.device).requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=hp.lr, foreach=True)
        self.rng = np.random.default_rng(config.seed)  # replay draws
        self.act_rng = new_state(config.seed)  # exploration and tie-breaks
        self.episode = 0  # learning episodes handed over
        self.started = 0  # learning episodes begun in a lane
        self.learn_steps = 0  # learning steps taken, over all lanes
        self.updates = 0
        self.update_clock = 0  # update times passed (learn_steps // train_every)

        max_steps = config.env.max_steps
        self.lanes = Lanes(hp.envs, hp.hidden, max_steps)
        self.replay = Replay(hp.envs, hp.replay_capacity, hp.segment, hp.hidden)
        self.ready: deque[int] = deque()  # lanes whose episode ended, in the order they ended
        self.greedy_lane = Lanes(1, hp.hidden, max_steps)
        self._no_replay = Replay(1, 2 * hp.segment, hp.segment, hp.hidden).arrays
        self._greedy_rng = new_state(0)

        # the actor: the online network's weights as float32 arrays (refreshed after updates)
        self.weights = (
            np.zeros((N_SYMBOLS, 4 * hp.hidden), np.float32),  # embedding @ W_ih^T + biases
            np.zeros((hp.hidden, 4 * hp.hidden), np.float32),  # W_hh^T
            np.zeros((hp.hidden, N_ACTIONS), np.float32),  # head W^T
            np.zeros(N_ACTIONS, np.float32),  # head bias
        )
        self._gates = np.zeros((3, 5 * hp.hidden), np.float32)  # the kernel's scratch
        self._refresh_actor()

        self.greedy = False
        self._open = False
        self._serving: int | None = None
        self._served = 0  # rows of the serving lane's episode handed over
        self._wall = 0.0

    # -- the actor -------------------------------------------------------------------------
    def _refresh_actor(self) -> None:
        """Copy the online network into the actor's arrays."""
        net = self.online
        x_table, w_hh_t, w_out_t, b_out = self.weights
        with torch.no_grad():
            lstm = net.lstm
            x = net.embed.weight @ lstm.weight_ih_l0.T + lstm.bias_ih_l0 + lstm.bias_hh_l0
            x_table[...] = x.cpu().numpy()
            w_hh_t[...] = lstm.weight_hh_l0.T.cpu().numpy()
            w_out_t[...] = net.head.weight.T.cpu().numpy()
            b_out[...] = net.head.bias.cpu().numpy()

    def prepare(self) -> None:
        """Load (or compile) the acting kernel: a call that takes no step."""
        g = self.greedy_lane
        drqn_lanes.run_lanes(g.lane, g.h, g.c, g.q, g.exploit, g.records, self._greedy_rng,
                      self.world, self.dataset.battery_actions, self.dataset.reserve_actions,
                      self.config.env.max_steps, self.weights, self._gates, self._no_replay,
                      self.hp.segment, False, 0, 0)

    def _start_lanes(self) -> None:
        """Begin an episode in every idle lane, while fewer than the budget have begun (and
        at least the one the trainer asks for)."""
        budget = max(self.config.episodes, self.episode + 1)
        lanes = self.lanes
        for e in range(len(lanes.lane)):
            if self.started >= budget:
                break
            if lanes.status(e) == drqn_lanes.IDLE:
                lanes.exploit[e] = self.config.learner.exploit_at(self.started)
                drqn_lanes.start_lane(e, lanes.lane, lanes.h, lanes.c, lanes.q, self.weights,
                               self._gates, self.replay.arrays, self.hp.segment, True)
                self.started += 1

    def _advance(self) -> None:
        """Step the lanes to the next update time or the end of an episode; update."""
        hp, lanes = self.hp, self.lanes
        limit = hp.train_every - self.learn_steps % hp.train_every
        taken = drqn_lanes.run_lanes(
            lanes.lane, lanes.h, lanes.c, lanes.q, lanes.exploit, lanes.records, self.act_rng,
            self.world, self.dataset.battery_actions, self.dataset.reserve_actions,
            self.config.env.max_steps, self.weights, self._gates, self.replay.arrays,
            hp.segment, True, 0, limit,
        )
        if taken == 0 and not (lanes.lane[:, drqn_lanes.STATUS] == drqn_lanes.FINISHED).any():
            raise RuntimeError("no lane is running")
        self.learn_steps += taken
        due = self.learn_steps // hp.train_every - self.update_clock
        self.update_clock += due
        if lanes.lane[:, drqn_lanes.HEAD].sum() >= hp.learning_starts:
            for _ in range(due):
                self._update()
        self.ready.extend(int(e) for e in np.flatnonzero(lanes.lane[:, drqn_lanes.STATUS] == drqn_lanes.FINISHED))

    # -- block by block (asmq.learners.base.Learner's interface) ---------------------------
    def start_episode(self, greedy: bool = False) -> None:
        """Begin a learning episode, or a frozen greedy one (no exploration, no learning)."""
        self.greedy = greedy
        self._serving, self._served, self._wall = None, 0, 0.0
        self._open = True
        if greedy:
            g = self.greedy_lane
            self._greedy_rng[0] = new_state(greedy_seed(self.config.seed, self.episode))[0]
            drqn_lanes.start_lane(0, g.lane, g.h, g.c, g.q, self.weights, self._gates,
                           self._no_replay, self.hp.segment, False)
        elif not self.ready:
            self._start_lanes()

    @property
    def _current(self) -> Lanes:
        return self.greedy_lane if self.greedy else self.lanes

    @property
    def episode_done(self) -> bool:
        if self._serving is None:
            return False
        return self._served >= self._current.lane[self._serving, drqn_lanes.STEPS]

    def run_block(self, limit: int, out: np.ndarray | None = None) -> np.ndarray:
        """At most `limit` more steps of the open episode, as records (a view of `out`, or
        of the lane's buffer, which the lane's next episode overwrites)."""
        if not self._open:
            raise RuntimeError("start_episode() first")
        started = time.perf_counter()
        if self._serving is None:
            if self.greedy:
                g = self.greedy_lane
                drqn_lanes.run_lanes(g.lane, g.h, g.c, g.q, g.exploit, g.records, self._greedy_rng,
                              self.world, self.dataset.battery_actions,
                              self.dataset.reserve_actions, self.config.env.max_steps,
                              self.weights, self._gates, self._no_replay, self.hp.segment,
                              False, self.config.learner.greedy_task_budget, _ALL)
                self._serving = 0
            else:
                while not self.ready:
                    self._advance()
                self._serving = self.ready.popleft()
        lanes, e = self._current, self._serving
        if out is not None:
            limit = min(limit, len(out))
        end = min(self._served + limit, int(lanes.lane[e, drqn_lanes.STEPS]))
        block = lanes.records[e, self._served:end]
        block["episode"] = self.episode
        if out is not None:
            out[: len(block)] = block
            block = out[: len(block)]
        self._served = end
        self._wall += time.perf_counter() - started
        return block

    def finish_episode(self) -> LearnerSummary:
        lanes, e = self._current, self._serving
        if e is None:
            raise RuntimeError("no episode was run")
        ln = lanes.lane[e]
        summary = LearnerSummary(
            episode=self.episode,
            greedy=self.greedy,
            total_steps=int(ln[drqn_lanes.STEPS]),
            total_reward=int(ln[drqn_lanes.REWARD]),
            tasks_completed=int(ln[drqn_lanes.K]),
            crashes=int(ln[drqn_lanes.CRASHES]),
            guided_steps=int(ln[drqn_lanes.GUIDED]),
            random_steps=int(ln[drqn_lanes.RANDOM]),
            history_nodes=0,
            terminated=int(ln[drqn_lanes.K]) == len(self.world[0]),
            wall_seconds=self._wall,
            stopped=bool(ln[drqn_lanes.STOPPED]),
        )
        ln[drqn_lanes.STATUS] = drqn_lanes.IDLE
        if not self.greedy:
            self.episode += 1
        self._open = False
        self._serving = None
        return summary

    # -- learning --------------------------------------------------------------------------
    def _update(self) -> None:
        """One Adam step on `batch` replayed segments (see the module docstring)."""
        sample = self.replay.sample(self.lanes.lane[:, drqn_lanes.HEAD], self.hp.batch, self.rng)
        if sample is None:
            return
        symbols, h0, c0, action, reward, bootstrap, acted = sample
        if not acted.any():
            return
        dev = self.device
        symbols = torch.from_numpy(symbols).to(dev)
        state = (torch.from_numpy(h0).unsqueeze(0).to(dev),
                 torch.from_numpy(c0).unsqueeze(0).to(dev))
        acted_t = torch.from_numpy(acted).to(dev)
        with torch.no_grad():
            next_q = self.target(symbols, state)[:, 1:].amax(dim=-1)
            target = torch.from_numpy(reward).to(dev) + torch.from_numpy(bootstrap).to(dev) * next_q
        q = self.online(symbols[:, :-1], state)
        q_taken = q.gather(-1, torch.from_numpy(action).to(dev).unsqueeze(-1)).squeeze(-1)
        loss = F.smooth_l1_loss(q_taken[acted_t], target[acted_t])
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.updates += 1
        if self.updates % self.hp.target_every == 0:
            self.target.load_state_dict(self.online.state_dict())
        self._refresh_actor()

    # -- checkpoints -----------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything the run needs to go on exactly (between episodes): networks, optimizer,
        replay, the lanes in flight with their records so far, random streams and counters.
        Tensors and plain values only, so it survives `torch.save` /
        `torch.load(weights_only=True)`."""
        if self._open:
            raise RuntimeError("state_dict() between episodes only")
        lanes = self.lanes
        flight = [e for e in range(len(lanes.lane)) if lanes.status(e) != drqn_lanes.IDLE]
        rows = np.concatenate([lanes.records[e, : lanes.lane[e, drqn_lanes.STEPS]] for e in flight]
                              or [empty_records(0)])
        return {
            "format": STATE_FORMAT,
            "online": self.online.state_dict(),
            "target": self.target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "replay": {k: torch.from_numpy(v) for k, v in self.replay.state().items()},
            "lanes": {
                "lane": torch.from_numpy(lanes.lane.copy()),
                "h": torch.from_numpy(lanes.h.copy()),
                "c": torch.from_numpy(lanes.c.copy()),
                "q": torch.from_numpy(lanes.q.copy()),
                "exploit": torch.from_numpy(lanes.exploit.copy()),
                "records": torch.from_numpy(rows.view(np.uint8).copy()),
            },
            "ready": list(self.ready),
            "rng": self.rng.bit_generator.state,
            "act_rng": int(self.act_rng[0]),
            "episode": self.episode,
            "started": self.started,
            "learn_steps": self.learn_steps,
            "updates": self.updates,
            "update_clock": self.update_clock,
        }

    def load_state_dict(self, state: dict) -> None:
        if state.get("format") != STATE_FORMAT:
            raise ValueError("not a DRQN trainer state of this version")
        lanes = self.lanes
        if state["lanes"]["lane"].shape != lanes.lane.shape:
            raise ValueError("the state's number of environments differs from this config's")
        self.replay.load({k: v.numpy() for k, v in state["replay"].items()})
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        self.optimizer.load_state_dict(state["optimizer"])
        for name in ("lane", "h", "c", "q", "exploit"):
            getattr(lanes, name)[...] = state["lanes"][name].numpy()
        rows = state["lanes"]["records"].numpy().view(STEP_DTYPE)
        at = 0
        for e in range(len(lanes.lane)):
            if lanes.status(e) != drqn_lanes.IDLE:
                n = int(lanes.lane[e, drqn_lanes.STEPS])
                lanes.records[e, :n] = rows[at : at + n]
                at += n
        self.ready = deque(int(e) for e in state["ready"])
        self.rng.bit_generator.state = state["rng"]
        self.act_rng[0] = np.uint64(state["act_rng"])
        self.episode = int(state["episode"])
        self.started = int(state["started"])
        self.learn_steps = int(state["learn_steps"])
        self.updates = int(state["updates"])
        self.update_clock = int(state["update_clock"])
        self._refresh_actor()

    def state_arrays(self) -> dict[str, np.ndarray]:
        """`state_dict()` as the bytes `torch.save` writes, in one array for the checkpoint."""
        buffer = io.BytesIO()
        torch.save(self.state_dict(), buffer)
        return {"torch_state": np.frombuffer(buffer.getvalue(), dtype=np.uint8)}

    def load_state_arrays(self, arrays) -> None:
        buffer = io.BytesIO(np.asarray(arrays["torch_state"], dtype=np.uint8).tobytes())
        self.load_state_dict(torch.load(buffer, weights_only=True))
