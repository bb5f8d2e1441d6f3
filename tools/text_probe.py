"""How much of the benchmark a small learned model gets from the text alone.

A diagnostic, not part of the system: a text-only transformer of the shipped policy's size
(hidden 128, 4 heads, FFN 256, 3 layers) learns p(a_t | instruction, the executed actions)
from the expert decisions of the training splits, with the policy's context layout read
literally: [BOS] words, a right-aligned block of the last 48 actions, [ASSIST]; position ids
counted back from [ASSIST]; a linear head at [ASSIST]. No images, no memory, no diffusion:
if this model cannot read the routes, DreamFly's vision and memory are not what limits it.

It reports teacher-forced arg-max accuracy on the validation split (comparable to
`dreamfly fit`), the confusion of expert against predicted action, and a blind arg-max
rollout scored kinematically: the actions integrated from the start pose (3/6/9 m moves,
30 degree turns, 3 m climbs and shifts; walls ignored), success when the end point is within
OpenFly's 20 m of the expert's, oracle success when any point was.

`--history-runs` adds two learned embeddings to each history token: its place in the run of
same-kind actions it belongs to (the 3/6/9 m moves are one kind) and that run's index, i.e.
how far along the current leg the UAV is and how many legs it has flown.

    python3 -m venv venv && venv/bin/pip install torch
    venv/bin/python tools/text_probe.py --data data --minutes 12 [--history-runs]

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
PAD, BOS, ASSIST, UNK = 0, 1, 2, 3
FIRST_ACTION = 4
FIRST_WORD = FIRST_ACTION + len(ACTIONS)
# Leg kinds, as sim/src/legs.rs cuts a route: the forward moves are one kind.
KIND = {0: 0, 1: 1, 8: 1, 9: 1, 2: 2, 3: 3, 4: 4, 5: 5, 6: 6, 7: 7}
MAX_RUN, MAX_LEG = 15, 31
FORWARD_M = {1: 3.0, 8: 6.0, 9: 9.0}
SUCCESS_RADIUS = 20.0


def words(text):
    """The same split as cloud/src/text.rs: alphanumerics and '-', lower-cased."""
    return [w.lower() for w in re.split(r"[^\w-]", text) if w and w != "-"]


def runs(actions):
    """(place in its run, run index) of each action, both from 1 and capped."""
    out, leg, place = [], 0, 0
    for i, a in enumerate(actions):
        if i == 0 or KIND[a] != KIND[actions[i - 1]]:
            leg, place = leg + 1, 0
        place += 1
        out.append((min(place, MAX_RUN), min(leg, MAX_LEG)))
    return out


class Context:
    """Builds the token row (and the run features) of one decision."""

    def __init__(self, vocab, history_runs):
        self.vocab, self.history_runs = vocab, history_runs

    def encode_words(self, instruction):
        return [FIRST_WORD + self.vocab[w] if w in self.vocab else UNK for w in words(instruction)]

    def row(self, ids, executed):
        recent = executed[-HISTORY:]
        tokens = [BOS] + ids + [PAD] * (HISTORY - len(recent)) + [FIRST_ACTION + a for a in recent] + [ASSIST]
        before = len(tokens) - 1 - len(recent)
        marks = runs(executed)[-HISTORY:] if self.history_runs else [(0, 0)] * len(recent)
        place = [0] * before + [p for p, _ in marks] + [0]
        leg = [0] * before + [g for _, g in marks] + [0]
        return tokens, place, leg


def batch(rows):
    n = max(len(r[0]) for r in rows)
    x = torch.zeros(len(rows), n, dtype=torch.long)
    place, leg = torch.zeros_like(x), torch.zeros_like(x)
    mask = torch.zeros(len(rows), n, dtype=torch.bool)
    for i, (t, p, g) in enumerate(rows):
        x[i, : len(t)], place[i, : len(t)], leg[i, : len(t)] = torch.tensor(t), torch.tensor(p), torch.tensor(g)
        mask[i, : len(t)] = True
    return x, place, leg, mask


class TextPolicy(nn.Module):
    def __init__(self, vocab_size, layers, d=128, max_len=512):
        super().__init__()
        self.tokens = nn.Embedding(vocab_size, d)
        self.positions = nn.Embedding(max_len, d)
        self.place = nn.Embedding(MAX_RUN + 1, d)
        self.leg = nn.Embedding(MAX_LEG + 1, d)
        layer = nn.TransformerEncoderLayer(d, 4, 256, 0.0, activation="gelu", batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.norm, self.head = nn.LayerNorm(d), nn.Linear(d, len(ACTIONS))
        self.max_len = max_len

    def forward(self, x, place, leg, mask):
        # Position ids counted back from [ASSIST], the last real token (slot_anchored_positions).
        lengths = mask.sum(1, keepdim=True)
        pos = (torch.arange(x.shape[1])[None] - lengths + self.max_len - 1).clamp(0, self.max_len - 1)
        h = self.tokens(x) + self.positions(pos) + self.place(place) + self.leg(leg)
        h = self.blocks(h, src_key_padding_mask=~mask)
        return self.head(self.norm(h[torch.arange(x.shape[0]), lengths[:, 0] - 1]))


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


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="data")
    ap.add_argument("--splits", default="train,train_more", help="training splits, comma-separated")
    ap.add_argument("--minutes", type=float, default=12.0, help="training time (the schedule is by time)")
    ap.add_argument("--layers", type=int, default=3)
    ap.add_argument("--history-runs", action="store_true")
    ap.add_argument("--rollouts", type=int, default=128, help="validation routes flown blind")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    torch.set_num_threads(2)
    torch.manual_seed(a.seed)
    rng = random.Random(a.seed)

    def load(split):
        with open(f"{a.data}/{split}.json") as f:
            return json.load(f)

    train = [e for s in a.splits.split(",") for e in load(s)]
    validation = load("validation")
    vocab = {}
    for e in train:
        for w in words(e["gpt_instruction"]):
            vocab.setdefault(w, len(vocab))
    ctx = Context(vocab, a.history_runs)

    def decisions(e):
        ids, acts = ctx.encode_words(e["gpt_instruction"]), e["action"]
        return [(ctx.row(ids, acts[:t]), acts[t]) for t in range(len(acts))]

    samples = sorted((d for e in train for d in decisions(e)), key=lambda d: len(d[0][0]))
    model = TextPolicy(FIRST_WORD + len(vocab), a.layers)
    opt = torch.optim.AdamW(model.parameters(), 1e-3, weight_decay=0.01)
    print(f"{len(samples)} decisions from {len(train)} routes, {len(vocab)} words, "
          f"{sum(p.numel() for p in model.parameters())} parameters", flush=True)

    # Batches of 64 from windows of 2048 decisions of similar length (less padding).
    start, step = time.time(), 0
    while (elapsed := time.time() - start) < a.minutes * 60:
        lo = rng.randrange(0, len(samples) - 2048)
        chosen = rng.sample(samples[lo : lo + 2048], 64)
        x, place, leg, mask = batch([r for r, _ in chosen])
        lr = 1e-3 * min(1.0, step / 100) * (0.1 + 0.45 * (1 + math.cos(math.pi * elapsed / (a.minutes * 60))))
        for g in opt.param_groups:
            g["lr"] = lr
        loss = nn.functional.cross_entropy(model(x, place, leg, mask), torch.tensor([y for _, y in chosen]))
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        if step % 500 == 0:
            print(f"step {step}, {elapsed:.0f} s, loss {loss.item():.3f}", flush=True)
    print(f"trained {step} steps in {time.time() - start:.0f} s", flush=True)

    model.eval()
    confusion = collections.Counter()
    with torch.no_grad():
        for e in validation:
            d = decisions(e)
            predicted = model(*batch([r for r, _ in d])).argmax(1).tolist()
            for (_, y), p in zip(d, predicted):
                confusion[(y, p)] += 1
    right = sum(n for (y, p), n in confusion.items() if y == p)
    total = sum(confusion.values())
    print(f"validation teacher-forced arg-max accuracy {100 * right / total:.1f} % ({right}/{total})")
    print("expert \\ predicted " + " ".join(f"{n:>5}" for n in ACTIONS))
    for y, name in enumerate(ACTIONS):
        print(f"{name:>18} " + " ".join(f"{confusion[(y, p)]:>5}" for p in range(len(ACTIONS))))

    flown = validation[: a.rollouts]
    ids = [ctx.encode_words(e["gpt_instruction"]) for e in flown]
    executed = [[] for _ in flown]
    live = list(range(len(flown)))
    with torch.no_grad():
        for _ in range(100):
            if not live:
                break
            chosen = model(*batch([ctx.row(ids[i], executed[i]) for i in live])).argmax(1).tolist()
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
          f"ended by Stop {sum(1 for x in executed if x[-1] == 0)} / {n}")


if __name__ == "__main__":
    main()
