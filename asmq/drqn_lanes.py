"""DRQN's acting, compiled: N environments ("lanes") stepped together by one LSTM.

One call of `run_lanes` advances every running lane one step per tick, for as many ticks as
the learner asks (until the next update is due) or until a lane's episode ends. Per lane and
step: the ε-greedy choice from the lane's action values, the record row (written into the
lane's own buffer: the learner hands the episode to the trainer once it is over), the rules
of docs/spec.md §2 (`asmq.kernels.step_physical`), and the symbols fed to the lane's LSTM
state: the action, the task marker when it completed a task, and after a crash a reset to
zero, the start symbol and the markers. All lanes share the weights, so the LSTM step of a
tick is one batched matrix-vector product per lane, written as loops (numba, no BLAS): at
these sizes a few microseconds for a step of every lane, whatever the training device.

Learning lanes also write every tick to their replay ring (`asmq.drqn_replay`):
the symbol, whether the state was reset, and on the tick whose output is the state acted in
the action, reward and bootstrap flag; every `segment` ticks the lane's LSTM state before
the tick. A greedy lane (learn=False) writes no replay and never explores.

Random draws, in lane order within a tick, from one SplitMix64 stream (`asmq.rng`): a
learning step draws u (explore when u >= the lane's exploit), then one draw among six when
it explores, else one draw among the maxima only when several actions share the maximum.
"""

from __future__ import annotations

import numba
import numpy as np

import asmq.jit  # noqa: F401  (a note on stderr when something compiles)
from asmq.fast import next_keys
from asmq.kernels import step_physical
from asmq.records import empty_records
from asmq.rng import below, random01
from asmq.symbols import MARKER

START = 7  # the start symbol, fed at the start of every history (and after a crash)
N_ACTIONS = 6

# lane[e, ...]: one lane's episode in progress
LANE_FIELDS = ("task", "y", "x", "sprays", "used", "steps", "crashes", "reward",
               "energy_key", "vertical_key", "horizontal_key", "task_key", "history_length",
               "guided", "random", "task_steps", "stopped", "status", "decision", "head")
(K, Y, X, SPRAYS, USED, STEPS, CRASHES, REWARD, KE, KV, KH, KT, HLEN, GUIDED, RANDOM,
 TASK_STEPS, STOPPED, STATUS, DECISION, HEAD) = range(len(LANE_FIELDS))
# lane[e, STATUS]
RUNNING, FINISHED, IDLE = 0, 1, 2


_LOG2E = np.float32(1.4426950408889634)
_LN2_HI = np.float32(0.693359375)  # ln 2 = _LN2_HI - _LN2_LO, the high part exact in float32
_LN2_LO = np.float32(2.12194440e-4)
_ONE, _TWO = np.float32(1.0), np.float32(2.0)


@numba.njit(cache=True)
def exp_into(z, out, bits):
    """out[:n] = exp(z[:n]) in float32 (relative error under 3e-7), for n = len(bits).

    Written out because a loop of libm calls does not vectorize, and the LSTM's gates were
    most of an acting step: e^x = 2^n e^f with n the nearest integer to x / ln 2, f = x - n ln 2
    (in two parts, so f keeps float32 precision) and e^f by its Taylor series to degree 6
    (|f| <= ln 2 / 2); 2^n is built in the exponent bits (`bits`, int32, viewed as float32)."""
    m = bits.shape[0]
    for j in range(m):
        x = min(max(z[j], np.float32(-87.0)), np.float32(87.0))
        n = np.floor(x * _LOG2E + np.float32(0.5))
        f = (x - n * _LN2_HI) + n * _LN2_LO
        p = np.float32(1.0 / 720.0)
        p = p * f + np.float32(1.0 / 120.0)
        p = p * f + np.float32(1.0 / 24.0)
        p = p * f + np.float32(1.0 / 6.0)
        p = p * f + np.float32(0.5)
        p = p * f + np.float32(1.0)
        out[j] = p * f + np.float32(1.0)
        bits[j] = (np.int32(n) + np.int32(127)) << np.int32(23)
    scale = bits.view(np.float32)
    for j in range(m):
        out[j] *= scale[j]


@numba.njit(cache=True)
def feed(e, symbol, reset, lane, h, c, weights, gates, replay, segment, learn):
    """One tick of lane e: reset its state if asked, store the tick (learning), step the
    LSTM. weights = (x_table [8, 4H], w_hh_t [H, 4H], w_out_t [H, 6], b_out [6]); torch's
    gate order (i, f, g, o). gates: float32 scratch [3, 5H]. replay = (symbol, reset,
    action, reward, bootstrap, h, c)."""
    x_table, w_hh_t = weights[0], weights[1]
    n = h.shape[1]
    if reset:
        h[e, :] = 0.0
        c[e, :] = 0.0
    if learn:
        r_symbol, r_reset, r_action, _, _, r_h, r_c = replay
        capacity = r_symbol.shape[1]
        head = lane[e, HEAD]
        i = head % capacity
        if head % segment == 0:
            slot = (head // segment) % r_h.shape[1]
            r_h[e, slot, :] = h[e, :]
            r_c[e, slot, :] = c[e, :]
        r_symbol[e, i] = symbol
        r_reset[e, i] = reset
        r_action[e, i] = -1
        lane[e, DECISION] = i
        lane[e, HEAD] = head + 1
    z, ez, bits = gates[0], gates[1], gates[2].view(np.int32)
    for j in range(4 * n):
        z[j] = x_table[symbol, j]
    for k in range(n):
        hk = h[e, k]
        for j in range(4 * n):
            z[j] += w_hh_t[k, j] * hk
    # sigmoid(v) = 1 / (1 + e^-v) for i, f, o; tanh(v) = 2 sigmoid(2v) - 1 for g and for c
    for j in range(4 * n):
        z[j] = -z[j]
    for j in range(2 * n, 3 * n):
        z[j] *= _TWO
    exp_into(z, ez, bits[: 4 * n])
    for k in range(n):
        i_gate = _ONE / (_ONE + ez[k])
        f_gate = _ONE / (_ONE + ez[n + k])
        g_gate = _TWO / (_ONE + ez[2 * n + k]) - _ONE
        c[e, k] = f_gate * c[e, k] + i_gate * g_gate
        z[k] = -_TWO * c[e, k]
    exp_into(z, ez[4 * n :], bits[:n])
    for k in range(n):
        o_gate = _ONE / (_ONE + ez[3 * n + k])
        h[e, k] = o_gate * (_TWO / (_ONE + ez[4 * n + k]) - _ONE)


@numba.njit(cache=True)
def action_values(e, h, q, weights):
    """q[e] = the head's six action values of lane e's state."""
    w_out_t, b_out = weights[2], weights[3]
    for a in range(N_ACTIONS):
        q[e, a] = b_out[a]
    for k in range(h.shape[1]):
        hk = h[e, k]
        for a in range(N_ACTIONS):
            q[e, a] += w_out_t[k, a] * hk


@numba.njit(cache=True)
def start_lane(e, lane, h, c, q, weights, gates, replay, segment, learn):
    """Begin an episode in lane e: the empty history, the start symbol fed from zero (the
    lane's replay goes on: its head is kept)."""
    head = lane[e, HEAD]
    lane[e, :] = 0
    lane[e, HEAD] = head
    lane[e, STATUS] = RUNNING
    feed(e, START, True, lane, h, c, weights, gates, replay, segment, learn)
    action_values(e, h, q, weights)


@numba.njit(cache=True)
def choose(e, q, explore_above, learn, rng):
    """(action, explored) for lane e: ε-greedy over q[e], ties broken by one draw."""
    if learn and random01(rng) >= explore_above:
        return below(rng, N_ACTIONS), True
    best = q[e, 0]
    for a in range(1, N_ACTIONS):
        if q[e, a] > best:
            best = q[e, a]
    ties = 0
    for a in range(N_ACTIONS):
        if q[e, a] == best:
            ties += 1
    pick = below(rng, ties) if ties > 1 else 0
    for a in range(N_ACTIONS):
        if q[e, a] == best:
            if pick == 0:
                return a, False
            pick -= 1
    return 0, False  # not reached (NaN values only)


@numba.njit(cache=True)
def run_lanes(lane, h, c, q, exploit, records, rng, world, battery, reserve, max_steps,
              weights, gates, replay, segment, learn, task_budget, step_limit):
    """Step every running lane, tick by tick, until at least `step_limit` steps are taken
    (in whole ticks) or some lane's episode ends; return the steps taken.
    world = (forward, right, need) per task; records [lanes, max_steps] of STEP_DTYPE;
    exploit [lanes]: each lane's greedy-choice probability; task_budget: a greedy lane
    stops after that many steps on one task (0: never)."""
    forward = world[0]
    n_tasks = len(forward)
    r_action, r_reward, r_bootstrap = replay[2], replay[3], replay[4]
    n_lanes = lane.shape[0]
    taken = 0
    ended = False
    while taken < step_limit and not ended:
        running = 0
        for e in range(n_lanes):
            if lane[e, STATUS] != RUNNING:
                continue
            running += 1
            a, explored = choose(e, q, exploit[e], learn, rng)
            k, y, x, sprays, used = lane[e, K], lane[e, Y], lane[e, X], lane[e, SPRAYS], \
                lane[e, USED]
            ke, kv, kh, kt = lane[e, KE], lane[e, KV], lane[e, KH], lane[e, KT]
            steps = lane[e, STEPS]
            r = records[e, steps]
            guided = False
            for j in range(N_ACTIONS):
                r.q[j] = q[e, j]
                r.t1[j] = np.nan
                r.t2[j] = np.nan
                if q[e, j] != 0:
                    guided = True
            r.episode = -1  # numbered when the learner hands the episode over
            r.step = steps
            r.node = -1
            r.history_length = lane[e, HLEN]
            r.action = a
            r.random = explored
            r.guided = guided
            r.energy_key = ke
            r.vertical_key = kv
            r.horizontal_key = kh
            r.task_key = kt
            r.task = k
            r.y = y
            r.x = x
            r.sprays = sprays
            r.used = used
            r.ene_size = 0
            r.pos_size = 0
            k, y, x, sprays, used, reward, boot, completed, crashed = step_physical(
                world[0], world[1], world[2], battery, reserve, k, y, x, sprays, used, a
            )
            r.reward = reward
            r.bootstrap = boot
            r.completed = completed
            r.crashed = crashed
            if learn:
                d = lane[e, DECISION]
                r_action[e, d] = a
                r_reward[e, d] = reward
                r_bootstrap[e, d] = boot
            lane[e, K], lane[e, Y], lane[e, X], lane[e, SPRAYS], lane[e, USED] = \
                k, y, x, sprays, used
            lane[e, REWARD] += reward
            lane[e, GUIDED] += guided
            lane[e, RANDOM] += explored

            ke, kv, kh, kt = next_keys(ke, kv, kh, kt, a)
            hlen = lane[e, HLEN] + 1
            feed(e, a, False, lane, h, c, weights, gates, replay, segment, learn)
            if completed:
                ke, kv, kh, kt = next_keys(ke, kv, kh, kt, MARKER)
                hlen += 1
                feed(e, MARKER, False, lane, h, c, weights, gates, replay, segment, learn)
            if crashed:  # the history is cleared to its markers: the state starts again
                lane[e, CRASHES] += 1
                ke, kv, kh, kt, hlen = 0, 0, 0, k, k
                feed(e, START, True, lane, h, c, weights, gates, replay, segment, learn)
                for _ in range(k):
                    feed(e, MARKER, False, lane, h, c, weights, gates, replay, segment, learn)
            action_values(e, h, q, weights)
            lane[e, KE], lane[e, KV], lane[e, KH], lane[e, KT], lane[e, HLEN] = \
                ke, kv, kh, kt, hlen
            steps += 1
            lane[e, STEPS] = steps
            lane[e, TASK_STEPS] = 0 if completed else lane[e, TASK_STEPS] + 1
            stopped = (not learn and task_budget > 0 and lane[e, TASK_STEPS] >= task_budget
                       and steps < max_steps)
            if k >= n_tasks or steps >= max_steps or stopped:
                lane[e, STOPPED] = stopped
                lane[e, STATUS] = FINISHED
                ended = True
        if running == 0:
            break
        taken += running
    return taken


class Lanes:
    """Environments stepped together: world state and counters (`drqn_LANE_FIELDS`),
    LSTM state, action values, exploit probability and the records of each lane's episode."""

    def __init__(self, n: int, hidden: int, max_steps: int):
        self.lane = np.zeros((n, len(LANE_FIELDS)), np.int64)
        self.lane[:, STATUS] = IDLE
        self.h = np.zeros((n, hidden), np.float32)
        self.c = np.zeros((n, hidden), np.float32)
        self.q = np.zeros((n, N_ACTIONS), np.float32)
        self.exploit = np.zeros(n, np.float64)
        self.records = empty_records((n, max_steps))

    def status(self, e: int) -> int:
        return int(self.lane[e, STATUS])
