"""The shipped policy's network passes in PyTorch, side by side with candle's, in one run.

An independent PyTorch re-implementation of DreamFly's policy network and LiteStop head
(cloud/src/policy/model.rs, litestop.rs), loaded from the same safetensors checkpoints. Each
round runs `dreamfly bench-policy --export-passes`, which builds real decisions of held-out
routes at batch 1, 4, 16 and 64, times candle's passes on them and writes the tensors and
candle's outputs; then this script checks that PyTorch reproduces every output (max |Δ| of the
logits, the arg-max of every action slot, the stop logits) and times the same passes on the
same tensors with the same repetitions. Candle and PyTorch alternate, round by round, so both
meet the same minutes of the machine. It prints the medians over the rounds and candle / PyTorch
per pass; with --compile also torch.compile's times.

The passes (bench_policy/passes.rs): `forward` context encoding + full backbone, `context`
context encoding + prefix pass, `slots` one slot pass over the prefix cache, `litestop` the
head, `decision` context + the slot passes a decision at batch 1 runs on average + litestop.

Run (PyTorch from PyPI; the script exits 0 with a note where torch is not installed):

    cargo build --release && dreamfly datagen --out data     # once
    python3 lab/tools/torch_policy.py --rounds 3 --threads 1
    python3 lab/tools/torch_policy.py --rounds 3 --threads 2 --compile
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

try:
    import torch
    import torch.nn.functional as F
    from safetensors.torch import load_file
except ImportError as e:  # the lab machine may not have PyTorch: say so and skip
    print(f"torch_policy.py: skipped, PyTorch is not installed ({e}); `pip install torch safetensors`")
    sys.exit(0)

PASSES = ["forward", "context", "slots", "litestop", "decision"]
EPS = 1e-5  # every layer norm of the policy and LiteStop


class Policy:
    """The network of model.rs over the checkpoint's tensors (f32, eval only)."""

    def __init__(self, w, cfg, litestop):
        self.w, self.cfg, self.stop = w, cfg, litestop
        self.d = cfg["hidden"]
        self.layers = cfg["layers"]
        self.heads = cfg["heads"]
        self.memory_heads = cfg["memory_heads"]
        self.k = cfg["k"]
        self.patch = cfg["patch"]
        self.memory = cfg["memory"] == "gated_cross_attention"

    def lin(self, name, x):
        return F.linear(x, self.w[f"{name}.weight"], self.w.get(f"{name}.bias"))

    def ln(self, name, x, w=None):
        w = w or self.w
        return F.layer_norm(x, (x.shape[-1],), w[f"{name}.weight"], w[f"{name}.bias"], EPS)

    def emb(self, name, ids):
        return F.embedding(ids, self.w[f"{name}.weight"])

    @staticmethod
    def split(x, heads):
        b, n, d = x.shape
        return x.reshape(b, n, heads, d // heads).transpose(1, 2)

    @staticmethod
    def merge(x):
        b, h, n, hd = x.shape
        return x.transpose(1, 2).reshape(b, n, h * hd)

    @staticmethod
    def attend(q, k, v, bias):
        scores = q @ k.transpose(-1, -2) * (q.shape[-1] ** -0.5) + bias
        return torch.softmax(scores, -1) @ v

    @staticmethod
    def key_bias(mask):
        return ((mask - 1.0) * 1e9)[:, None, None, :]

    def encode_context(self, pixels, cells, slots, valid):
        b, c, h, w = pixels.shape
        p = self.patch
        patches = pixels.reshape(b, c, h // p, p, w // p, p).permute(0, 2, 4, 1, 3, 5).reshape(b, -1, c * p * p)
        stem = F.silu(self.lin("patch_embed", patches))
        z = self.lin("project", torch.cat([stem, cells], 2))
        if not self.memory:
            return z
        e = self.lin("memory.phi2", F.silu(self.lin("memory.phi1", slots)))
        q = self.split(self.lin("memory.wq", z), self.memory_heads)
        k = self.split(self.lin("memory.wk", e), self.memory_heads)
        v = self.split(self.lin("memory.wv", e), self.memory_heads)
        c = self.merge(self.attend(q, k, v, self.key_bias(valid)))
        c = c * valid.amax(1, keepdim=True)[:, :, None]
        gate = torch.tanh(self.lin("memory.wg", z)) + 1.0
        return z + gate * self.lin("memory.wo", c)

    def embed(self, ids, place, leg, clause):
        return self.emb("tokens", ids) + self.emb("run_place", place) + self.emb("run_leg", leg) + self.emb("clause", clause)

    def qkv(self, i, x):
        b, n, d = x.shape
        qkv = self.lin(f"blocks.{i}.qkv", self.ln(f"blocks.{i}.ln1", x))
        qkv = qkv.reshape(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        return qkv[0], qkv[1], qkv[2]

    def finish(self, i, x, attended):
        x = x + self.lin(f"blocks.{i}.out", self.merge(attended))
        return x + self.lin(f"blocks.{i}.down", F.silu(self.lin(f"blocks.{i}.up", self.ln(f"blocks.{i}.ln2", x))))

    def backbone(self, context, t, part):
        words = self.embed(t[f"{part}.ids"], t[f"{part}.place"], t[f"{part}.leg"], t[f"{part}.clause"])
        x = torch.cat([context, words], 1) + self.emb("positions", t[f"{part}.positions"])
        bias = self.key_bias(t[f"{part}.key_mask"]) + t[f"{part}.structure"]
        keys, values = [], []
        for i in range(self.layers):
            q, k, v = self.qkv(i, x)
            x = self.finish(i, x, self.attend(q, k, v, bias))
            keys.append(k)
            values.append(v)
        return x, keys, values

    def head(self, x):
        return self.lin("lm_head", self.ln("ln_f", x))

    def forward(self, context, t):
        b, _, d = context.shape
        x, _, _ = self.backbone(context, t, "full")
        picked = x.reshape(-1, d)[t["full.queries"]]
        return self.head(picked).reshape(b, self.k, -1)

    def encode_prefix(self, context, t):
        b, _, d = context.shape
        x, keys, values = self.backbone(context, t, "context")
        assist = x.reshape(-1, d)[t["context.assist_index"]][:, None, :]
        return keys, values, self.key_bias(t["context.key_mask"]), assist, t["context.slot_positions"]

    def forward_slots(self, cache, slot_ids):
        keys, values, bias, assist, slot_positions = cache
        b, k = slot_ids.shape
        zero = torch.zeros_like(slot_ids)
        x = self.embed(slot_ids, zero, zero, zero) + self.emb("positions", slot_positions)
        bias = torch.cat([bias, torch.zeros(b, 1, 1, k)], 3)
        for i in range(self.layers):
            q, kk, v = self.qkv(i, x)
            tc = keys[i].shape[2]
            scores = torch.cat([q @ keys[i].transpose(-1, -2), q @ kk.transpose(-1, -2)], 3)
            w = torch.softmax(scores * (q.shape[-1] ** -0.5) + bias, -1)
            x = self.finish(i, x, w[..., :tc] @ values[i] + w[..., tc:] @ v)
        picked = assist if k == 1 else torch.cat([assist, x[:, : k - 1]], 1)
        return self.head(picked)

    def litestop(self, h0):
        s = self.stop
        h = F.silu(F.linear(self.ln("ln", h0, s), s["fc1.weight"], s["fc1.bias"]))
        return F.linear(h, s["fc2.weight"], s["fc2.bias"]).squeeze(1)


def batch_tensors(all_tensors, b):
    prefix = f"b{b}."
    return {k[len(prefix):]: v for k, v in all_tensors.items() if k.startswith(prefix)}


def passes(model, t, slot_passes, action_range, compiled=None):
    """The five passes on one batch's tensors, as zero-argument callables."""
    m = compiled or model
    x = (t["pixels"], t["cells"], t["slots"], t["slot_valid"])
    ids = t["slot_ids"]
    a0, n_actions = action_range
    cache = model.encode_prefix(model.encode_context(*x), t)
    h0 = t["out.h0"]

    def decision():
        cache = m.encode_prefix(m.encode_context(*x), t)
        for _ in range(slot_passes):
            last = m.forward_slots(cache, ids)
        return m.litestop(last[..., a0 : a0 + n_actions].reshape(ids.shape[0], -1))

    return {
        "forward": lambda: m.forward(m.encode_context(*x), t),
        "context": lambda: m.encode_prefix(m.encode_context(*x), t),
        "slots": lambda: m.forward_slots(cache, ids),
        "litestop": lambda: m.litestop(h0),
        "decision": decision,
    }


def median_ms(f, reps):
    f()
    ms = []
    for _ in range(reps):
        start = time.perf_counter()
        f()
        ms.append((time.perf_counter() - start) * 1e3)
    return statistics.median(ms)


class Compiled:
    """torch.compile of each method, compiled on first use (one graph per batch size)."""

    def __init__(self, model):
        self.forward = torch.compile(model.forward)
        self.encode_prefix = torch.compile(model.encode_prefix)
        self.encode_context = torch.compile(model.encode_context)
        self.forward_slots = torch.compile(model.forward_slots)
        self.litestop = torch.compile(model.litestop)


def check(model, t, slot_passes, action_range):
    """Max |Δ| of every output against candle's, and how many action slots agree on the arg-max."""
    a0, n = action_range
    with torch.no_grad():
        ctx = model.encode_context(t["pixels"], t["cells"], t["slots"], t["slot_valid"])
        full = model.forward(ctx, t)
        slots = model.forward_slots(model.encode_prefix(ctx, t), t["slot_ids"])
        stop = model.litestop(t["out.h0"])
    diff = lambda a, b: float((a - b).abs().max())
    argmax = lambda a, b: int((a[..., a0 : a0 + n].argmax(-1) == b[..., a0 : a0 + n].argmax(-1)).sum())
    return {
        "forward": diff(full, t["out.forward"]),
        "slots": diff(slots, t["out.slots"]),
        "litestop": diff(stop, t["out.litestop"]),
        "argmax": (argmax(full, t["out.forward"]) + argmax(slots, t["out.slots"]), 2 * full.shape[0] * full.shape[1]),
    }


# dreamfly raises glibc's mmap and trim thresholds at start (src/main.rs keep_freed_memory), so
# that freed tensor buffers serve the next op instead of being unmapped and faulted in again;
# PyTorch gets the same tunables, through glibc's environment variables, before it starts.
MALLOC = {"MALLOC_MMAP_THRESHOLD_": str(256 << 20), "MALLOC_TRIM_THRESHOLD_": str(512 << 20)}


def main():
    if any(os.environ.get(k) != v for k, v in MALLOC.items()):
        os.execve(sys.executable, [sys.executable, *sys.argv], {**os.environ, **MALLOC})
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bin", default=os.environ.get("DREAMFLY_BIN", "target/release/dreamfly"))
    ap.add_argument("--data", default="data")
    ap.add_argument("--model", default="models/policy")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1, help="kernel threads of both sides")
    ap.add_argument("--compile", action="store_true", help="also time torch.compile (inductor, C++)")
    ap.add_argument("--decisions", type=int, default=60, help="bench-policy's batch-1 decisions per round")
    args = ap.parse_args()

    if not Path(args.bin).is_file():
        sys.exit(f"no dreamfly binary at {args.bin}: `cargo build --release`, or name it with --bin or DREAMFLY_BIN")
    torch.set_num_threads(args.threads)
    cfg = json.loads(Path(args.model, "policy.json").read_text())["model"]
    weights = load_file(str(Path(args.model, "policy.safetensors")))
    stop = load_file(str(Path(args.model, "litestop.safetensors")))
    model = Policy(weights, cfg, stop)
    compiled = Compiled(model) if args.compile else None

    sides = ["candle", "eager"] + (["compiled"] if compiled else [])
    runs = {}  # (side, batch, pass) -> [median ms per round]
    env = dict(os.environ, RAYON_NUM_THREADS=str(args.threads))
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            cmd = [args.bin, "bench-policy", "--data", args.data, "--model", args.model,
                   "--decisions", str(args.decisions), "--export-passes", tmp]
            done = subprocess.run(cmd, env=env, capture_output=True, text=True)
            if done.returncode != 0:
                sys.exit(f"{' '.join(cmd)} failed ({done.returncode}):\n{done.stderr}")
            candle = json.loads(Path(tmp, "candle.json").read_text())
            tensors = load_file(str(Path(tmp, "passes.safetensors")))
            slot_passes = candle["slot_passes_per_decision"]
            action_range = tuple(candle["action_tokens"])
            for b_text, timed in candle["batches"].items():
                b = int(b_text)
                t = batch_tensors(tensors, b)
                if r == 0:
                    c = check(model, t, slot_passes, action_range)
                    print(f"batch {b}: PyTorch vs candle max |Δ| forward {c['forward']:.2e}, slot pass {c['slots']:.2e}, "
                          f"LiteStop {c['litestop']:.2e}; arg-max agrees on {c['argmax'][0]}/{c['argmax'][1]} slots")
                for name in PASSES:
                    runs.setdefault(("candle", b, name), []).append(timed[name]["median_ms"])
                with torch.no_grad():
                    for side, m in [("eager", None), ("compiled", compiled)][: len(sides) - 1]:
                        fs = passes(model, t, slot_passes, action_range, m)
                        for name in PASSES:
                            runs.setdefault((side, b, name), []).append(median_ms(fs[name], timed[name]["reps"]))
            print(f"round {r + 1}/{args.rounds} done", file=sys.stderr)

    print(f"\n{args.threads} kernel thread(s) each side, {args.rounds} rounds (candle, then PyTorch, each round), "
          f"medians of the rounds' medians (ms); a decision = context + {slot_passes} slot passes + LiteStop")
    head = "| batch | pass | candle | PyTorch eager | candle / eager |" + (" torch.compile | candle / compile |" if compiled else "")
    print(head)
    print("|---:|---|---:|---:|---:|" + ("---:|---:|" if compiled else ""))
    batches = sorted({b for (_, b, _) in runs})
    for b in batches:
        for name in PASSES:
            med = {s: statistics.median(runs[(s, b, name)]) for s in sides}
            row = f"| {b} | {name} | {med['candle']:.3f} | {med['eager']:.3f} | {med['candle'] / med['eager']:.2f} |"
            if compiled:
                row += f" {med['compiled']:.3f} | {med['candle'] / med['compiled']:.2f} |"
            print(row)


if __name__ == "__main__":
    main()
