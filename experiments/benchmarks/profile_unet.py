"""Where the U-Net training step spends its time on XLA CPU, per layer kind and per XLA op.

Traces a few jitted training steps of the benchmark net (``bench_unet.py``'s: batch 64, 32 x 32
x 18 tiles, features (16, 32, 64, 128), GroupNorm, Adam) with ``jax.profiler``, joins each XLA
thunk's time to the compiled HLO's ``op_name`` metadata, and prints milliseconds per step by
category (``conv3x3`` / ``groupnorm`` / ``gate`` / ``upconv`` / ..., forward or backward) and
the slowest ops with their shapes. This is how the GroupNorm statistics and the conv kernel
gradients were found to dominate (issue 5's closing notes).

    .venv/bin/python experiments/benchmarks/profile_unet.py [--steps 5] [--top 40] [--core N]

``--core N`` pins the process to one CPU core (steadier numbers on a shared machine).
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import tempfile


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5, help="traced steps (after 3 warm-up steps)")
    ap.add_argument("--top", type=int, default=40, help="slowest ops to list")
    ap.add_argument("--core", type=int, default=None, help="pin to this CPU core")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--k", type=int, default=32)
    args = ap.parse_args()
    if args.core is not None:
        os.sched_setaffinity(0, [args.core])

    import jax
    import jax.numpy as jnp
    import numpy as np
    import optax

    from sssjax.models import get_model

    model = get_model("attention_unet", features=(16, 32, 64, 128))
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.random((args.batch, args.k, args.k, 18), dtype=np.float32))
    y = jnp.asarray(rng.random((args.batch, args.k, args.k, 3), dtype=np.float32) * 0.1)
    params = model.init(jax.random.key(0), x[:1])["params"]
    tx = optax.adam(1e-3)
    state = tx.init(params)

    def step(p, s, x, y):
        loss, g = jax.value_and_grad(lambda p: jnp.mean((model.apply({"params": p}, x) - y) ** 2))(p)
        u, s = tx.update(g, s, p)
        return optax.apply_updates(p, u), s, loss

    compiled = jax.jit(step, donate_argnums=(0, 1)).lower(params, state, x, y).compile()
    for _ in range(3):
        params, state, loss = compiled(params, state, x, y)
    loss.block_until_ready()
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            for _ in range(args.steps):
                params, state, loss = compiled(params, state, x, y)
                loss.block_until_ready()
        trace = json.load(gzip.open(glob.glob(os.path.join(d, "**", "*.json.gz"), recursive=True)[0]))
    ms = collections.defaultdict(float)
    for e in trace["traceEvents"]:
        if e.get("ph") == "X":
            ms[e["name"]] += e["dur"] / args.steps / 1e3

    ops = {}  # HLO instruction name -> (shape, opcode, op_name)
    for line in compiled.as_text().splitlines():
        m = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = (\(.*?\)|\S+) ([\w\-]+)\(", line)
        if m:
            meta = re.search(r'op_name="([^"]+)"', line)
            target = re.search(r'custom_call_target="([^"]+)"', line)
            opcode = target.group(1) if target else m.group(3)
            ops[m.group(1)] = (m.group(2), opcode, meta.group(1) if meta else "")

    def category(op: str, opcode: str) -> str:
        if opcode.startswith("sssjax_"):  # native kernels (sssjax.kernels): no layer metadata
            return "native " + opcode.removeprefix("sssjax_")
        if "Conv3x3" in op or opcode == "convolution":
            return "conv3x3"
        for key, cat in (("GroupNorm", "groupnorm"), ("gate", "gate"), ("ConvTranspose", "upconv"), ("head", "head")):
            if key in op:
                return cat
        return ("other: " + op.split("/")[-1]) if op else "no metadata (layout copies)"

    cats: dict[tuple[str, str], float] = collections.defaultdict(float)
    total = 0.0
    for name, t in ms.items():
        if name in ops:
            shape, opcode, op = ops[name]
            direction = (
                "backward"
                if "transpose(" in op or opcode.endswith(("wgrad", "wgrad2", "_tn", "_bwd"))
                else "forward"
                if op
                else "either pass"
            )
            cats[(category(op, opcode), direction)] += t
            total += t
    print(f"XLA ops: {total:.1f} ms per training step (batch {args.batch}, K={args.k}, {args.steps} traced steps)")
    for (cat, direction), t in sorted(cats.items(), key=lambda kv: -kv[1]):
        if t >= 0.5:
            print(f"  {t:7.1f} ms  {cat} [{direction}]")
    print(f"\nslowest {args.top} ops:")
    for name, t in sorted(((n, t) for n, t in ms.items() if n in ops), key=lambda kv: -kv[1])[: args.top]:
        shape, opcode, op = ops[name]
        print(f"  {t:6.2f} ms  {opcode:<12} {shape.split('{')[0]:<24} {op.replace('jit(step)/', '')[:80]}")


if __name__ == "__main__":
    main()
