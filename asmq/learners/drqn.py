"""DRQN: the paper's deep-RL baseline (§5.3; docs/spec.md §4 `drqn`), in one file, CleanRL style.

The network. An LSTM reads the history one symbol at a time: the six actions, the task
marker (6) as a step of its own, and a start symbol (7) that this module adds at the start
of every history, so that the empty history has a state of its own. The symbol's embedding
goes through one LSTM layer and a linear head gives the six action values. The LSTM state is
carried from step to step, never recomputed from the start: a step feeds its action (and the
marker when it completed a task); a crash clears the history to its markers, so the state is
reset to zero and the start symbol and the markers are fed again.

Acting. The actor is a float32 copy of the online network in numpy arrays, refreshed after
every update, with the LSTM step compiled by numba (the symbols are discrete, so the input
projection is a table of 8 rows). One step costs a few microseconds, whatever the training
device; Q(s, .) in the records is the actor's, that is the network before the next update.

Learning (DQN on replayed history segments, with R2D2's stored state). Every learning step's
symbols go to a ring buffer of ticks (one tick = one symbol fed) with, on the tick whose output
is the state acted in, the action, reward and bootstrap flag, and every `segment` ticks the
actor's LSTM state before that tick. Every `train_every` learning steps one Adam update on
`batch` segments drawn uniformly: both networks start from the stored state and run the
segment's ticks (the target network one tick further); the Huber loss is on
r + bootstrap * max_a Q_target(s', a), where s' is the output of the next tick (a bootstrapped
step always feeds exactly one symbol). A segment is cut where the state was reset (an episode
start or a crash). The target network is a copy of the online one, renewed every
`target_every` updates. Exploration is ε-greedy with the learner's exploit probability.

Random streams: the networks' initial weights from `torch.manual_seed(seed)` (in a forked
stream, so torch's global state is left alone); exploration, tie-breaks and replay draws
from one numpy generator seeded with the run's seed; a greedy episode has its own generator
(`asmq.learners.base.greedy_seed`), takes no exploration action, writes nothing and learns nothing.
On the CPU the same config and seed give the same run (torch's CPU kernels are deterministic
for a fixed thread count, `learner.drqn.threads`); CUDA runs are not guaranteed bit-exact.

Records: the step rows of `asmq.records.STEP_DTYPE` with the compiled learners' meaning;
there is no history tree (node = -1, `history_nodes` = 0) and no temporary table (t1, t2
NaN; ene_size, pos_size 0); the similarity keys are still computed from the history with
`asmq.tree.child_keys`, so the evaluator and the figures treat every learner alike.
"""

from __future__ import annotations

import io
import time

import numba
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from asmq.config import RunConfig
from asmq.dataset import Dataset, generate_dataset
from asmq.env import PlantProtectionEnv
from asmq.learners.base import Learner, LearnerSummary, greedy_seed
from asmq.records import empty_records
from asmq.symbols import MARKER
from asmq.tree import child_keys

START = 7  # the start symbol, fed at the start of every history
N_SYMBOLS = 8  # f b l r p e, the task marker, the start symbol
N_ACTIONS = 6
STATE_FORMAT = "asmq-drqn-1"


def resolve_device(name: str) -> torch.device:
    """The torch device for `learner.drqn.device`: cpu, cuda (which must be there) or auto
    (CUDA when available)."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("learner.drqn.device is cuda, but torch sees no CUDA device")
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


@numba.njit(cache=True)
def actor_tick(symbol, x_table, w_hh_t, w_out_t, b_out, h, c, gates, q):
    """Feed one symbol to the actor's LSTM (h, c updated in place) and fill q with the action
    values of the new state. Torch's gate order (i, f, g, o); w_hh_t = W_hh^T, [H, 4H].
    Returns (the first argmax of q, how many actions share the maximum)."""
    n = h.shape[0]
    for j in range(4 * n):
        gates[j] = x_table[symbol, j]
    for k in range(n):
        hk = h[k]
        for j in range(4 * n):
            gates[j] += w_hh_t[k, j] * hk
    for k in range(n):
        i = 1.0 / (1.0 + np.exp(-gates[k]))
        f = 1.0 / (1.0 + np.exp(-gates[n + k]))
        g = np.tanh(gates[2 * n + k])
        o = 1.0 / (1.0 + np.exp(-gates[3 * n + k]))
        c[k] = f * c[k] + i * g
        h[k] = o * np.tanh(c[k])
    for a in range(N_ACTIONS):
        q[a] = b_out[a]
    for k in range(n):
        hk = h[k]
        for a in range(N_ACTIONS):
            q[a] += w_out_t[k, a] * hk
    best = 0
    for a in range(1, N_ACTIONS):
        if q[a] > q[best]:
            best = a
    ties = 0
    for a in range(N_ACTIONS):
        if q[a] == q[best]:
            ties += 1
    return best, ties


class DRQNLearner(Learner):
    """The DRQN learner behind `asmq.learners.base.Learner`'s interface (blocks of step records)."""

    def __init__(self, config: RunConfig, dataset: Dataset | None = None):
        self.config = config
        self.hp = hp = config.learner.drqn
        self.dataset = dataset if dataset is not None else generate_dataset(config)
        self.env = PlantProtectionEnv(  # the rules (and the check that every task can be done)
            self.dataset.tasks,
            self.dataset.battery_actions,
            self.dataset.reserve_actions,
            config.env.max_steps,
        )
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
        self.rng = np.random.default_rng(config.seed)
        self.episode = 0  # learning episodes finished
        self.learn_steps = 0  # learning steps taken, over all episodes
        self.updates = 0

        # replay: a ring of ticks, and the actor's state every `segment` ticks
        seg, hidden = hp.segment, hp.hidden
        self.n_slots = hp.replay_capacity // seg
        self.capacity = self.n_slots * seg
        self.head = 0  # ticks written, ever
        self.r_symbol = np.zeros(self.capacity, np.int64)
        self.r_reset = np.zeros(self.capacity, np.bool_)
        self.r_action = np.full(self.capacity, -1, np.int64)  # -1: not a state acted in
        self.r_reward = np.zeros(self.capacity, np.float32)
        self.r_bootstrap = np.zeros(self.capacity, np.bool_)
        self.r_h = np.zeros((self.n_slots, hidden), np.float32)
        self.r_c = np.zeros((self.n_slots, hidden), np.float32)
        self._offsets = np.arange(seg + 1)

        # the actor: weights (refreshed after every update) and its state
        self._x_table = np.zeros((N_SYMBOLS, 4 * hidden), np.float32)
        self._w_hh_t = np.zeros((hidden, 4 * hidden), np.float32)
        self._w_out_t = np.zeros((hidden, N_ACTIONS), np.float32)
        self._b_out = np.zeros(N_ACTIONS, np.float32)
        self._h = np.zeros(hidden, np.float32)
        self._c = np.zeros(hidden, np.float32)
        self._gates = np.zeros(4 * hidden, np.float32)
        self._q = np.zeros(N_ACTIONS, np.float32)
        self._refresh_actor()

        self.greedy = False
        self._episode_rng = self.rng
        self._records = empty_records(config.env.max_steps)
        self._open = False
        self._wall = 0.0
        self._guided = self._random = 0
        self._reward = 0
        self._best, self._ties = 0, 1
        self._keys = (0, 0, 0, 0)
        self._hlen = 0
        self._decision = -1  # ring index of the tick whose output is the current state

    # -- the actor -----------------------------------------------------------------------
    def _refresh_actor(self) -> None:
        """Copy the online network into the actor's arrays."""
        net = self.online
        with torch.no_grad():
            lstm = net.lstm
            x = net.embed.weight @ lstm.weight_ih_l0.T + lstm.bias_ih_l0 + lstm.bias_hh_l0
            self._x_table[...] = x.cpu().numpy()
            self._w_hh_t[...] = lstm.weight_hh_l0.T.cpu().numpy()
            self._w_out_t[...] = net.head.weight.T.cpu().numpy()
            self._b_out[...] = net.head.bias.cpu().numpy()

    def _feed(self, symbol: int, reset: bool = False) -> None:
        """One tick: reset the state if asked, store the tick (learning), step the LSTM."""
        if reset:
            self._h[:] = 0.0
            self._c[:] = 0.0
        if not self.greedy:
            head = self.head
            i = head % self.capacity
            if head % self.hp.segment == 0:
                slot = (head // self.hp.segment) % self.n_slots
                self.r_h[slot] = self._h
                self.r_c[slot] = self._c
            self.r_symbol[i] = symbol
            self.r_reset[i] = reset
            self.r_action[i] = -1
            self._decision = i
            self.head = head + 1
        self._best, self._ties = actor_tick(
            symbol, self._x_table, self._w_hh_t, self._w_out_t, self._b_out,
            self._h, self._c, self._gates, self._q,
        )  # fmt: skip

    # -- block by block (asmq.learners.base.Learner's interface) ---------------------------------
    def start_episode(self, greedy: bool = False) -> None:
        """Begin a learning episode, or a frozen greedy one (no exploration, no learning)."""
        self.greedy = greedy
        self._episode_rng = (
            np.random.default_rng(greedy_seed(self.config.seed, self.episode))
            if greedy
            else self.rng
        )
        self.env.reset()
        self._keys = (0, 0, 0, 0)
        self._hlen = 0
        self._guided = self._random = 0
        self._reward = 0
        self._wall = 0.0
        self._open = True
        self._feed(START, reset=True)

    @property
    def episode_done(self) -> bool:
        return self.env.done

    def run_block(self, limit: int, out: np.ndarray | None = None) -> np.ndarray:
        """Run at most `limit` more steps of the open episode; return their records (a view
        of `out`, or of an internal buffer that the next call overwrites)."""
        if not self._open:
            raise RuntimeError("start_episode() first")
        out = self._records if out is None else out
        started = time.perf_counter()
        env, rng, q = self.env, self._episode_rng, self._q
        learn = not self.greedy
        explore_above = self.config.learner.exploit_at(self.episode)  # docs/spec.md §4's schedule
        train_every, learning_starts = self.hp.train_every, self.hp.learning_starts
        cols = [out[name] for name in (
            "history_length", "action", "random", "energy_key", "vertical_key",
            "horizontal_key", "task_key", "task", "y", "x", "sprays", "used", "reward",
            "bootstrap", "completed", "crashed",
        )]  # fmt: skip
        (c_hlen, c_action, c_random, c_ke, c_kv, c_kh, c_kt, c_task, c_y, c_x, c_sprays,
         c_used, c_reward, c_boot, c_completed, c_crashed) = cols  # fmt: skip
        c_q = out["q"]
        first_step = env.steps
        n, limit = 0, min(limit, len(out))
        keys, hlen = self._keys, self._hlen
        while n < limit and not env.done:
            explore = learn and rng.random() >= explore_above
            if explore:
                action = int(rng.integers(N_ACTIONS))
            elif self._ties > 1:
                action = int(rng.choice(np.flatnonzero(q == q[self._best])))
            else:
                action = self._best
            task, y, x, sprays, used = env.physical
            c_q[n] = q
            outcome = env.step(action)
            c_hlen[n] = hlen
            c_action[n] = action
            c_random[n] = explore
            c_ke[n], c_kv[n], c_kh[n], c_kt[n] = keys
            c_task[n], c_y[n], c_x[n], c_sprays[n], c_used[n] = task, y, x, sprays, used
            c_reward[n] = outcome.reward
            c_boot[n] = outcome.bootstrap
            c_completed[n] = outcome.completed
            c_crashed[n] = outcome.crashed
            self._reward += outcome.reward
            if learn:
                d = self._decision
                self.r_action[d] = action
                self.r_reward[d] = outcome.reward
                self.r_bootstrap[d] = outcome.bootstrap

            keys = child_keys(keys, action)
            hlen += 1
            self._feed(action)
            if outcome.completed:
                keys = child_keys(keys, MARKER)
                hlen += 1
                self._feed(MARKER)
            if outcome.crashed:
                k = env.physical.task_index
                keys, hlen = (0, 0, 0, k), k
                self._feed(START, reset=True)
                for _ in range(k):
                    self._feed(MARKER)
            n += 1
            if learn:
                self.learn_steps += 1
                if self.learn_steps % train_every == 0 and self.head >= learning_starts:
                    self._update()
        self._keys, self._hlen = keys, hlen

        block = out[:n]
        block["episode"] = self.episode
        block["step"] = np.arange(first_step, first_step + n)
        block["node"] = -1
        block["guided"] = (block["q"] != 0).any(axis=1)
        block["t1"] = np.nan
        block["t2"] = np.nan
        block["ene_size"] = 0
        block["pos_size"] = 0
        self._guided += int(block["guided"].sum())
        self._random += int(block["random"].sum())
        self._wall += time.perf_counter() - started
        return block

    def finish_episode(self) -> LearnerSummary:
        env = self.env
        summary = LearnerSummary(
            episode=self.episode,
            greedy=self.greedy,
            total_steps=env.steps,
            total_reward=self._reward,
            tasks_completed=env.physical.task_index,
            crashes=env.crashes,
            guided_steps=self._guided,
            random_steps=self._random,
            history_nodes=0,
            terminated=env.physical.task_index == len(env.tasks),
            wall_seconds=self._wall,
        )
        if not self.greedy:
            self.episode += 1
        self._open = False
        return summary


    # -- learning --------------------------------------------------------------------------
    def _update(self) -> None:
        """One Adam step on `batch` replayed segments (see the module docstring)."""
        hp, seg = self.hp, self.hp.segment
        # segment j covers ticks [j*seg, j*seg + seg], all written and none overwritten yet
        lo = max(0, -(-(self.head - self.capacity) // seg))
        hi = (self.head - seg - 1) // seg
        if hi < lo:
            return
        slots = self.rng.integers(lo, hi + 1, size=hp.batch)
        ticks = (slots[:, None] * seg + self._offsets) % self.capacity  # [B, seg + 1]
        # a tick belongs to the segment's run until the state is reset again
        run = np.ones(ticks.shape, np.bool_)
        run[:, 1:] = np.cumsum(self.r_reset[ticks[:, 1:]], axis=1) == 0
        action = self.r_action[ticks[:, :-1]]
        acted = (action >= 0) & run[:, :-1]
        if not acted.any():
            return
        bootstrap = self.r_bootstrap[ticks[:, :-1]] & run[:, 1:]
        reward = self.r_reward[ticks[:, :-1]]

        dev = self.device
        symbols = torch.from_numpy(self.r_symbol[ticks]).to(dev)
        h0 = torch.from_numpy(self.r_h[slots % self.n_slots]).unsqueeze(0).to(dev)
        c0 = torch.from_numpy(self.r_c[slots % self.n_slots]).unsqueeze(0).to(dev)
        acted_t = torch.from_numpy(acted).to(dev)
        with torch.no_grad():
            next_q = self.target(symbols, (h0, c0))[:, 1:].amax(dim=-1)
            target = torch.from_numpy(reward).to(dev) + (
                torch.from_numpy(bootstrap).to(dev) * next_q
            )
        q = self.online(symbols[:, :-1], (h0, c0))
        index = torch.from_numpy(np.maximum(action, 0)).to(dev).unsqueeze(-1)
        q_taken = q.gather(-1, index).squeeze(-1)
        loss = F.smooth_l1_loss(q_taken[acted_t], target[acted_t])
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.updates += 1
        if self.updates % hp.target_every == 0:
            self.target.load_state_dict(self.online.state_dict())
        self._refresh_actor()

    # -- checkpoints -----------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything the run needs to go on exactly (between episodes): networks, optimizer,
        replay, random stream and counters. Tensors and plain values only, so it survives
        `torch.save` / `torch.load(weights_only=True)`."""
        if self._open:
            raise RuntimeError("state_dict() between episodes only")
        replay = {
            name: torch.from_numpy(getattr(self, name).copy())
            for name in ("r_symbol", "r_reset", "r_action", "r_reward", "r_bootstrap", "r_h",
                         "r_c")
        }  # fmt: skip
        return {
            "format": STATE_FORMAT,
            "online": self.online.state_dict(),
            "target": self.target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "replay": replay,
            "head": self.head,
            "rng": self.rng.bit_generator.state,
            "episode": self.episode,
            "learn_steps": self.learn_steps,
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict) -> None:
        if state.get("format") != STATE_FORMAT:
            raise ValueError("not a DRQN trainer state")
        if state["replay"]["r_symbol"].shape[0] != self.capacity:
            raise ValueError("the state's replay capacity differs from this config's")
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        self.optimizer.load_state_dict(state["optimizer"])
        for name, tensor in state["replay"].items():
            getattr(self, name)[...] = tensor.numpy()
        self.head = int(state["head"])
        self.rng.bit_generator.state = state["rng"]
        self.episode = int(state["episode"])
        self.learn_steps = int(state["learn_steps"])
        self.updates = int(state["updates"])
        self._refresh_actor()

    def state_arrays(self) -> dict[str, np.ndarray]:
        """`state_dict()` as the bytes `torch.save` writes, in one array for the checkpoint."""
        buffer = io.BytesIO()
        torch.save(self.state_dict(), buffer)
        return {"torch_state": np.frombuffer(buffer.getvalue(), dtype=np.uint8)}

    def load_state_arrays(self, arrays) -> None:
        buffer = io.BytesIO(np.asarray(arrays["torch_state"], dtype=np.uint8).tobytes())
        self.load_state_dict(torch.load(buffer, weights_only=True))
