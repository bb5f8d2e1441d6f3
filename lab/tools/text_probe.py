"""How much of the benchmark a small learned model gets from the text alone.

A diagnostic, not part of the system: a text-only transformer of the shipped policy's size
(hidden 128, 4 heads, FFN 256, 3 layers) learns p(a_t | instruction, the executed actions)
from the expert routes of the training splits. No images, no memory, no diffusion: if this
model cannot read the routes, DreamFly's vision and memory are not what limits it.

Two ways to lay out and supervise the text:

- per decision (the default), the policy's context layout read literally: [BOS] words, a
  right-aligned block of the last 48 actions, [ASSIST]; position ids counted back from
  [ASSIST]; a linear head at [ASSIST]; one supervised decision per row, as DreamFly trains.
- `--whole-routes`: [BOS] words [ASSIST] a_0 a_1 ... in sequence order, the words attending to
  each other and each action only to what came before it (a prefix language model); every
  action of a route is supervised in one forward, so a step sees about 36 times the decisions.
- `--then-slots MINUTES` continues a `--whole-routes` model one decision per row, DreamFly's
  way: the executed actions, then K = 4 [MASK] slots that see the whole row, slot h read at
  the position before it (Dream's shift), cross entropy weighted γ^h = 0.7^h. Whether the
  reading survives that switch is what a pretrained DreamFly backbone would depend on.

It reports teacher-forced arg-max accuracy and NLL on the validation split (comparable to
`dreamfly lab fit`), the confusion of expert against predicted action, and a blind arg-max
rollout scored kinematically: the actions integrated from the start pose (3/6/9 m moves,
30 degree turns, 3 m climbs and shifts; walls ignored), success when the end point is within
OpenFly's 20 m of the expert's, oracle success when any point was.

`--history-runs` adds two learned embeddings to each executed action's token (the history
block per decision, every action with `--whole-routes`): its place in the run of same-kind
actions it belongs to (the 3/6/9 m moves are one kind) and that run's index, i.e. how far
along the current leg the UAV is and how many legs it has flown (DreamFly's `--run-marks`).
`--clauses` (with `--whole-routes`) adds one to each word: the index of its clause, the
pieces of the text between , . ; and :.

`--candle-init` draws the linear weights as candle_nn::linear does (Kaiming normal with gain
sqrt 2, about 2.4 times PyTorch's default scale), to tell the policy's initialisation apart from
what else differs between this model and DreamFly's reader; `--silu` and `--full-head` give it
the policy's feed-forward activation and a head over the whole vocabulary. `--steps N` trains N
steps with the schedule by step instead of by `--minutes` (the `--then-slots` stage stays timed),
and `--rollouts 0` skips the flights.

`--splits` takes split names in `--data` or paths to more routes in the same format, e.g. a
larger split made with `dreamfly datagen --config` (docs/results.md has the config).

    python3 -m venv venv && venv/bin/pip install torch
    venv/bin/python lab/tools/text_probe.py --data data --minutes 12 [--history-runs] [--whole-routes [--clauses] [--then-slots 6]]

(docs/results.md, "What a learned reader gets from the text", has the numbers.)
"""

import argparse
import collections
import json
import math
import random
import re
import time

import torch
import torch.nn as nn

HISTORY = 48
ACTIONS = "Stop F3 TL TR Up Down L R F6 F9".split()
PAD, BOS, ASSIST, UNK, MASK = 0, 1, 2, 3, 4
FIRST_ACTION = 5
FIRST_WORD = FIRST_ACTION + len(ACTIONS)
# Leg kinds, as sim/src/legs.rs cuts a route: the forward moves are one kind.
KIND = {0: 0, 1: 1, 8: 1, 9: 1, 2: 2, 3: 3, 4: 4, 5: 5, 6: 6, 7: 7}
MAX_RUN, MAX_LEG = 15, 31
FORWARD_M = {1: 3.0, 8: 6.0, 9: 9.0}
SUCCESS_RADIUS = 20.0
MAX_LEN = 512
HEADS = 4
# The paper's chunk length and horizon weight (issue #4 defaults).
K, GAMMA = 4, 0.7


def words(text):
    """The same split as cloud/src/text.rs: alphanumerics and '-', lower-cased."""
    return [w.lower() for w in re.split(r"[^\w-]", text) if w and w != "-"]


def clauses(text):
    """Each word's clause, from 1 and capped: the pieces between , . ; : (segment ids)."""
    return [min(i + 1, MAX_LEG) for i, piece in enumerate(re.split(r"[,.;:]", text)) for _ in words(piece)]


def runs(actions):
    """(place in its run, run index) of each action, both from 1 and capped."""
    out, leg, place = [], 0, 0
    for i, a in enumerate(actions):
        if i == 0 or KIND[a] != KIND[actions[i - 1]]:
            leg, place = leg + 1, 0
        place += 1
        out.append((min(place, MAX_RUN), min(leg, MAX_LEG)))
    return out


class Row:
    """One token row. Every position sees the first `prefix` tokens and those before it;
    positions from `open_from` on see the whole row. The next action is read at `read`;
    `targets` maps a position to (expert action, loss weight), `scored` is what evaluation counts."""

    def __init__(self, tokens, prefix, read, open_from=None, place=None, leg=None, clause=None):
        self.tokens, self.prefix, self.read = tokens, prefix, read
        self.open_from = len(tokens) if open_from is None else open_from
        self.place = place or [0] * len(tokens)
        self.leg = leg or [0] * len(tokens)
        self.clause = clause or [0] * len(tokens)
        self.targets, self.scored = {}, set()


def route_tokens(ids, executed):
    """[BOS] words [ASSIST] executed actions, in sequence order."""
    return [BOS] + ids + [ASSIST] + [FIRST_ACTION + a for a in executed]


def decision_rows(layout, ids, actions, chunk):
    """One row per decision t, supervising a_t … a_{t+chunk-1} from its read position on,
    weighted γ^h; evaluation counts the first."""
    rows = []
    for t in range(len(actions)):
        row = layout.row(ids, actions[:t])
        row.targets = {row.read + h: (a, GAMMA**h) for h, a in enumerate(actions[t : t + chunk])}
        row.scored = {row.read}
        rows.append(row)
    return rows


class DecisionLayout:
    """The policy's layout: one decision per row, read at [ASSIST]."""

    anchored = True
    # Rows per step, drawn from a window of this many rows of similar length (less padding).
    per_batch, window = 64, 2048

    def __init__(self, history_runs):
        self.history_runs = history_runs

    def row(self, ids, executed):
        ids = ids[0]
        recent = executed[-HISTORY:]
        tokens = [BOS] + ids + [PAD] * (HISTORY - len(recent)) + [FIRST_ACTION + a for a in recent] + [ASSIST]
        before = len(tokens) - 1 - len(recent)
        marks = runs(executed)[-HISTORY:] if self.history_runs else [(0, 0)] * len(recent)
        place = [0] * before + [p for p, _ in marks] + [0]
        leg = [0] * before + [g for _, g in marks] + [0]
        return Row(tokens, len(tokens), len(tokens) - 1, place=place, leg=leg)

    def training_rows(self, ids, actions):
        return decision_rows(self, ids, actions, 1)


class RouteLayout:
    """Whole routes as a prefix language model: a_t is read at the token before it.
    With `history_runs` each executed action carries its (place in run, run index) marks; a
    word's clause (`clauses`) rides along in `ids` as (id, clause) pairs when given."""

    anchored = False
    # 32 routes are about 1160 decisions.
    per_batch, window = 32, 512

    def __init__(self, history_runs=False):
        self.history_runs = history_runs

    def row(self, ids, executed):
        word_ids, word_clauses = ids
        tokens = route_tokens(word_ids, executed)
        marks = runs(executed) if self.history_runs else [(0, 0)] * len(executed)
        before = len(word_ids) + 2
        place = [0] * before + [p for p, _ in marks]
        leg = [0] * before + [g for _, g in marks]
        clause = [0] + word_clauses + [0] * (len(executed) + 1)
        return Row(tokens, before, len(tokens) - 1, place=place, leg=leg, clause=clause)

    def training_rows(self, ids, actions):
        row = self.row(ids, actions[:-1])
        row.targets = {row.prefix - 1 + t: (a, 1.0) for t, a in enumerate(actions)}
        row.scored = set(row.targets)
        return [row]


class SlotLayout:
    """DreamFly's chunk read on the route layout: the executed actions, then K [MASK] slots
    that see everything; slot h's logits are read at the position before it (Dream's shift),
    so the first is read where the route layout reads a_t. Weighted γ^h, as L_act."""

    anchored = False
    per_batch, window = DecisionLayout.per_batch, DecisionLayout.window

    def row(self, ids, executed):
        context = route_tokens(ids[0], executed)
        return Row(context + [MASK] * K, len(ids[0]) + 2, len(context) - 1, open_from=len(context))

    def training_rows(self, ids, actions):
        return decision_rows(self, ids, actions, K)


def batch(rows):
    n = max(len(r.tokens) for r in rows)
    x = torch.zeros(len(rows), n, dtype=torch.long)
    place, leg, clause = torch.zeros_like(x), torch.zeros_like(x), torch.zeros_like(x)
    y, weight = torch.full_like(x, -100), torch.zeros(x.shape)
    scored = torch.zeros(x.shape, dtype=torch.bool)
    for i, r in enumerate(rows):
        x[i, : len(r.tokens)], place[i, : len(r.tokens)], leg[i, : len(r.tokens)] = (
            torch.tensor(r.tokens), torch.tensor(r.place), torch.tensor(r.leg))
        clause[i, : len(r.tokens)] = torch.tensor(r.clause)
        for at, (a, w) in r.targets.items():
            y[i, at], weight[i, at] = a, w
        scored[i, list(r.scored)] = True
    shape = {name: torch.tensor([getattr(r, name) for r in rows]) for name in ("prefix", "read", "open_from")}
    shape["lengths"] = torch.tensor([len(r.tokens) for r in rows])
    return x, (place, leg, clause), shape, y, weight, scored


class TextPolicy(nn.Module):
    def __init__(self, vocab_size, layers, d=128, silu=False, full_head=False):
        super().__init__()
        # With a head over the whole vocabulary (DreamFly's LM head) the actions' logits are
        # its slice from FIRST_ACTION on.
        self.offset = FIRST_ACTION if full_head else 0
        self.tokens = nn.Embedding(vocab_size, d)
        self.positions = nn.Embedding(MAX_LEN, d)
        self.place = nn.Embedding(MAX_RUN + 1, d)
        self.leg = nn.Embedding(MAX_LEG + 1, d)
        self.clause = nn.Embedding(MAX_LEG + 1, d)
        activation = nn.functional.silu if silu else "gelu"
        layer = nn.TransformerEncoderLayer(d, HEADS, 256, 0.0, activation=activation, batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.norm, self.head = nn.LayerNorm(d), nn.Linear(d, vocab_size if full_head else len(ACTIONS))

    def candle_init(self):
        """Every linear weight as candle_nn::linear draws it (Kaiming normal, gain sqrt 2, fan in),
        biases uniform in +-1/sqrt(fan in): what DreamFly's policy starts from."""
        def draw(weight, bias, fan_in):
            nn.init.normal_(weight, 0.0, math.sqrt(2.0 / fan_in))
            if bias is not None:
                nn.init.uniform_(bias, -1 / math.sqrt(fan_in), 1 / math.sqrt(fan_in))

        with torch.no_grad():
            for m in self.modules():
                if isinstance(m, nn.Linear):
                    draw(m.weight, m.bias, m.in_features)
                elif isinstance(m, nn.MultiheadAttention):
                    # Its packed q/k/v projection is not an nn.Linear (candle's is one Linear).
                    draw(m.in_proj_weight, m.in_proj_bias, m.embed_dim)

    def head_targets(self, y):
        """Expert actions (-100 where none) as indices into the head's output."""
        return torch.where(y >= 0, y + self.offset, y)

    def action_logits(self, logits):
        return logits[..., self.offset : self.offset + len(ACTIONS)]

    def forward(self, x, marks, shape, anchored):
        """The head's logits at every position (b, n, actions or the whole vocabulary)."""
        at, lengths = torch.arange(x.shape[1]), shape["lengths"]
        if anchored:
            # Position ids counted back from [ASSIST], the last real token (slot_anchored_positions).
            pos = (at[None] - lengths[:, None] + MAX_LEN - 1).clamp(0, MAX_LEN - 1)
        else:
            pos = at[None].expand(x.shape[0], -1)
        q, k = at[None, :, None], at[None, None, :]
        seen = (k <= q) | (k < shape["prefix"][:, None, None]) | (q >= shape["open_from"][:, None, None])
        seen = (seen & (k < lengths[:, None, None])) | torch.eye(x.shape[1], dtype=torch.bool)
        mask = torch.zeros(seen.shape).masked_fill(~seen, float("-inf")).repeat_interleave(HEADS, 0)
        place, leg, clause = marks
        h = self.tokens(x) + self.positions(pos) + self.place(place) + self.leg(leg) + self.clause(clause)
        return self.head(self.norm(self.blocks(h, mask=mask)))


def next_actions(model, layout, contexts):
    """Arg-max next action for each (instruction ids, executed actions)."""
    x, marks, shape, *_ = batch([layout.row(ids, executed) for ids, executed in contexts])
    logits = model(x, marks, shape, layout.anchored)
    return model.action_logits(logits[torch.arange(x.shape[0]), shape["read"]]).argmax(1).tolist()


def integrate(actions):
    """Every point the actions reach from the origin, heading along +x; walls ignored."""
    x = y = z = yaw = 0.0
    points = [(x, y, z)]
    for a in actions:
        if a == 0:
            break
        if a in FORWARD_M:
            x, y = x + FORWARD_M[a] * math.cos(yaw), y + FORWARD_M[a] * math.sin(yaw)
        elif a in (2, 3):
            yaw += math.pi / 6 if a == 2 else -math.pi / 6
        elif a in (4, 5):
            z += 3.0 if a == 4 else -3.0
        elif a in (6, 7):
            side = 1.0 if a == 6 else -1.0
            x, y = x - side * 3.0 * math.sin(yaw), y + side * 3.0 * math.cos(yaw)
        points.append((x, y, z))
    return points


def fit(model, layout, samples, minutes, rng, steps=None):
    """AdamW at 1e-3 with warm-up and a cosine schedule over `minutes` (or `steps`, if given),
    batches as the layout says."""
    per_batch, window = layout.per_batch, min(layout.window, len(samples))
    opt = torch.optim.AdamW(model.parameters(), 1e-3, weight_decay=0.01)
    model.train()
    start, step, seen = time.time(), 0, 0
    def done():
        return step / steps if steps else (time.time() - start) / (minutes * 60)

    while done() < 1.0:
        elapsed = time.time() - start
        lo = rng.randrange(0, len(samples) - window + 1)
        x, marks, shape, y, weight, _ = batch(rng.sample(samples[lo : lo + window], per_batch))
        lr = 1e-3 * min(1.0, step / 100) * (0.1 + 0.45 * (1 + math.cos(math.pi * done())))
        for g in opt.param_groups:
            g["lr"] = lr
        logits = model(x, marks, shape, layout.anchored)
        ce = nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]), model.head_targets(y).reshape(-1),
                                         reduction="none")
        loss = (ce * weight.reshape(-1)).sum() / weight.sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        seen += int((y >= 0).sum())
        if step % 250 == 0:
            print(f"step {step}, {elapsed:.0f} s, {seen} supervised actions, loss {loss.item():.3f}", flush=True)
    print(f"trained {step} steps ({seen} supervised actions) in {time.time() - start:.0f} s", flush=True)


def evaluate(model, layout, validation, encode, rollouts):
    """Teacher-forced accuracy, NLL and confusion on validation, then blind arg-max flights."""
    model.eval()
    confusion, nll = collections.Counter(), 0.0
    with torch.no_grad():
        for e in validation:
            x, marks, shape, y, _, scored = batch(layout.training_rows(encode(e["gpt_instruction"]), e["action"]))
            logits = model(x, marks, shape, layout.anchored)[scored]
            nll += nn.functional.cross_entropy(logits, model.head_targets(y[scored]), reduction="sum").item()
            for expert, predicted in zip(y[scored].tolist(), model.action_logits(logits).argmax(-1).tolist()):
                confusion[(expert, predicted)] += 1
    right = sum(n for (y, p), n in confusion.items() if y == p)
    total = sum(confusion.values())
    print(f"validation teacher-forced arg-max accuracy {100 * right / total:.1f} % ({right}/{total}), "
          f"NLL {nll / total:.3f} nats")
    print("expert \\ predicted " + " ".join(f"{n:>5}" for n in ACTIONS))
    for y, name in enumerate(ACTIONS):
        print(f"{name:>18} " + " ".join(f"{confusion[(y, p)]:>5}" for p in range(len(ACTIONS))))

    if rollouts == 0:
        return
    flown = validation[:rollouts]
    ids = [encode(e["gpt_instruction"]) for e in flown]
    executed = [[] for _ in flown]
    live = list(range(len(flown)))
    with torch.no_grad():
        for _ in range(100):
            if not live:
                break
            chosen = next_actions(model, layout, [(ids[i], executed[i]) for i in live])
            for i, act in zip(live, chosen):
                executed[i].append(act)
            live = [i for i, act in zip(live, chosen) if act != 0]
    success = oracle = first_leg = 0
    for e, acts in zip(flown, executed):
        goal = integrate(e["action"])[-1]
        points = integrate(acts)
        success += math.dist(points[-1], goal) < SUCCESS_RADIUS
        oracle += any(math.dist(p, goal) < SUCCESS_RADIUS for p in points)
        first_leg += KIND[acts[0]] == KIND[e["action"][0]]
    n = len(flown)
    print(f"blind rollout on {n} validation routes (walls ignored): SR {100 * success / n:.1f} %, "
          f"OSR {100 * oracle / n:.1f} %, first move of the expert's kind {100 * first_leg / n:.1f} %, "
          f"ended by Stop {sum(1 for x in executed if x[-1] == 0)} / {n}", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="data")
    ap.add_argument("--splits", default="train,train_more",
                    help="training splits, comma-separated: names in --data or paths to .json files")
    ap.add_argument("--minutes", type=float, default=12.0, help="training time (the schedule is by time)")
    ap.add_argument("--layers", type=int, default=3)
    ap.add_argument("--history-runs", action="store_true")
    ap.add_argument("--clauses", action="store_true",
                    help="with --whole-routes: each word carries its clause (pieces between , . ; :)")
    ap.add_argument("--whole-routes", action="store_true")
    ap.add_argument("--then-slots", type=float, default=0.0, metavar="MINUTES",
                    help="with --whole-routes: then fine-tune this long on K = 4 [MASK] slots per decision")
    ap.add_argument("--rollouts", type=int, default=128, help="validation routes flown blind")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--candle-init", action="store_true",
                    help="draw the linear weights as candle_nn::linear does (the policy's init)")
    ap.add_argument("--silu", action="store_true", help="SiLU in the feed-forward layers, as DreamFly's blocks")
    ap.add_argument("--full-head", action="store_true",
                    help="a head over the whole vocabulary, as DreamFly's LM head (accuracy over the actions' slice)")
    ap.add_argument("--steps", type=int, help="train this many steps, the schedule by step, instead of --minutes")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    if a.clauses and not a.whole_routes:
        ap.error("--clauses marks the words of the route layout (--whole-routes)")
    if a.then_slots and not a.whole_routes:
        ap.error("--then-slots continues a --whole-routes model (the same position layout)")
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    rng = random.Random(a.seed)

    def load(split):
        with open(split if split.endswith(".json") else f"{a.data}/{split}.json") as f:
            return json.load(f)

    train = [e for s in a.splits.split(",") for e in load(s)]
    validation = load("validation")
    vocab = {}
    for e in train:
        for w in words(e["gpt_instruction"]):
            vocab.setdefault(w, len(vocab))

    def encode(instruction):
        ids = [FIRST_WORD + vocab[w] if w in vocab else UNK for w in words(instruction)]
        marks = clauses(instruction) if a.clauses else [0] * len(ids)
        assert len(marks) == len(ids), "clauses() splits the text into the same words"
        return ids, marks

    def rows(layout):
        made = (r for e in train for r in layout.training_rows(encode(e["gpt_instruction"]), e["action"]))
        return sorted(made, key=lambda r: len(r.tokens))

    layout = RouteLayout(a.history_runs) if a.whole_routes else DecisionLayout(a.history_runs)
    model = TextPolicy(FIRST_WORD + len(vocab), a.layers, silu=a.silu, full_head=a.full_head)
    if a.candle_init:
        model.candle_init()
    print(f"{sum(len(e['action']) for e in train)} decisions from {len(train)} routes, {len(vocab)} words, "
          f"{sum(p.numel() for p in model.parameters())} parameters", flush=True)
    fit(model, layout, rows(layout), a.minutes, rng, a.steps)
    evaluate(model, layout, validation, encode, a.rollouts)
    if a.then_slots:
        print(f"fine-tuning on {K} [MASK] slots per decision", flush=True)
        slots = SlotLayout()
        fit(model, slots, rows(slots), a.then_slots, rng)
        evaluate(model, slots, validation, encode, a.rollouts)


if __name__ == "__main__":
    main()
