"""Training throughput of sssjax's Attention U-Net beside the same net in PyTorch (CPU).

One training step is forward + backward + Adam update of the footprint net (paper, "Learning
Footprint Prediction") on a fixed batch: 64 tiles of 32 x 32 x 18 (six RGB PSP frames) ->
32 x 32 x 3 footprints, features (16, 32, 64, 128), GroupNorm, softplus output, MSE loss.
Each row runs in its own subprocess (XLA flags must be set before jax is imported):

- sssjax, jitted ``train_step``, ``conv_impl="auto"`` (the CPU default: the native C++ kernels of
  ``sssjax.kernels``), ``"im2col"``, ``"xla"``; and ``"auto"`` data parallel over one XLA host
  device per core (``jax.sharding.Mesh`` on the batch axis), which is what the ``sssjax`` CLI and
  experiment scripts run on a CPU machine (``sssjax/hostdevices.py``), with the native kernels
  and without them (``SSSJAX_NATIVE_KERNELS=0``: XLA's own convolutions, the previous default);
- with ``--flags``: ``"auto"`` under each XLA CPU flag set in ``JAX_VARIANTS``;
- PyTorch, the same architecture (``torch_worker`` below), NCHW and channels_last, on all
  cores and on one thread, in a separate venv ``.venv-torch`` so that torch never becomes a
  project dependency. If the venv is missing it is created with
  ``python3 -m venv .venv-torch && .venv-torch/bin/pip install torch==2.13.0 numpy``.

The machine may be shared: rows are interleaved over ``--rounds`` and each keeps its best
round; the table also gives process CPU milliseconds per step, which contention inflates
less than wall time (busy-waiting thread pools inflate it too).

Run: ``.venv/bin/python experiments/benchmarks/bench_unet.py`` (``--quick``: tiny sizes,
seconds; ``--no-torch``: sssjax rows only; ``--flags``: the XLA flag sweep).
Prints samples/s per row, the ratio to the best PyTorch row, and best sssjax / best PyTorch.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
from sssjax.hostdevices import default_count  # noqa: E402  (no JAX import)

TORCH_VENV = ROOT / ".venv-torch"
TORCH_REQUIREMENT = "torch==2.13.0"

# XLA CPU variants of the "auto" row tried with --flags: (XLA_FLAGS, host devices). The flag
# names are ones this jaxlib knows (strings in libjax_common.so).
JAX_VARIANTS: dict[str, tuple[str, int, int | None]] = {
    "ynnpack off": ("--xla_cpu_experimental_ynn_fusion_type=", 1, None),
    "xnnpack on": ("--xla_cpu_use_xnnpack=true", 1, None),
    "onednn on": ("--xla_cpu_use_onednn=true", 1, None),
    "eigen single-thread": ("--xla_cpu_multi_thread_eigen=false", 1, None),
    "fast math": ("--xla_cpu_enable_fast_math=true", 1, None),
    "2 host devices": ("--xla_force_host_platform_device_count=2", 2, None),
    "2 host devices, ynnpack off": (
        "--xla_force_host_platform_device_count=2 --xla_cpu_experimental_ynn_fusion_type=",
        2,
        None,
    ),
    # Pinned to one core, beside PyTorch's one-thread rows: less exposed to other load.
    "1 core": ("", 1, 1),
    "1 core, ynnpack off": ("--xla_cpu_experimental_ynn_fusion_type=", 1, 1),
}


def _median(xs: list[float]) -> float:
    xs = sorted(xs)
    n = len(xs)
    return xs[n // 2] if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2])


def _time_steps(step, *, steps: int, batch: int) -> tuple[dict, object]:
    """Run ``step()`` (one blocking training step; returns the loss) ``steps`` times: the median
    wall time as samples/s and ms, process CPU ms per step, and the last loss."""
    times = []
    cpu0 = time.process_time()
    for _ in range(steps):
        t = time.perf_counter()
        loss = step()
        times.append(time.perf_counter() - t)
    med = _median(times)
    cpu_ms = 1e3 * (time.process_time() - cpu0) / steps
    return {"samples_per_s": batch / med, "step_ms": 1e3 * med, "cpu_ms": cpu_ms}, loss


# --------------------------------------------------------------------------- sssjax worker


def jax_worker(cfg: dict) -> dict:
    """Time the jitted sssjax train step; returns {"samples_per_s", "step_ms", "loss"}."""
    if cfg.get("cores"):
        # Before jax starts its thread pools, which size themselves to the allowed CPUs.
        os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[: cfg["cores"]])
    if cfg.get("native") is False:  # the XLA formulations only (before sssjax is imported)
        os.environ["SSSJAX_NATIVE_KERNELS"] = "0"
    import jax
    import jax.numpy as jnp
    import numpy as np
    import optax

    from sssjax.models import get_model

    model = get_model("attention_unet", features=tuple(cfg["features"]), conv_impl=cfg["conv_impl"])
    rng = np.random.default_rng(0)
    b, k, cin, cout = cfg["batch"], cfg["k"], cfg["cin"], cfg["cout"]
    x = jnp.asarray(rng.random((b, k, k, cin), dtype=np.float32))
    y = jnp.asarray(rng.random((b, k, k, cout), dtype=np.float32) * 0.1)
    params = model.init(jax.random.key(0), x[:1])["params"]
    tx = optax.adam(1e-3)
    opt_state = tx.init(params)
    devices = jax.devices()[: cfg.get("devices", 1)]
    if len(devices) != cfg.get("devices", 1):
        raise RuntimeError(f"asked for {cfg['devices']} devices, jax has {len(jax.devices())}")
    # Data parallel on the batch axis (docs/design.md: Mesh + shardings); one device: plain jit.
    mesh = jax.sharding.Mesh(np.array(devices), ("data",))
    batch_sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))
    replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    x, y = jax.device_put(x, batch_sharding), jax.device_put(y, batch_sharding)
    params, opt_state = jax.device_put((params, opt_state), replicated)

    def train_step(params, opt_state, x, y):
        def loss_fn(p):
            return jnp.mean(jnp.square(model.apply({"params": p}, x) - y))

        loss, grads = jax.value_and_grad(loss_fn)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    step = jax.jit(train_step, donate_argnums=(0, 1), out_shardings=replicated)
    t0 = time.perf_counter()
    params, opt_state, loss = step(params, opt_state, x, y)
    loss.block_until_ready()
    compile_s = time.perf_counter() - t0
    state = [params, opt_state]

    def blocking_step():
        state[0], state[1], loss = step(state[0], state[1], x, y)
        return loss.block_until_ready()

    for _ in range(cfg["warmup"]):
        blocking_step()
    res, loss = _time_steps(blocking_step, steps=cfg["steps"], batch=b)
    return {**res, "loss": float(loss), "compile_s": compile_s, "backend": jax.default_backend()}


# --------------------------------------------------------------------------- torch worker


def torch_worker(cfg: dict) -> dict:
    """Time the same Attention U-Net in PyTorch; runs inside .venv-torch."""
    import numpy as np
    import torch
    import torch.nn.functional as F
    from torch import nn

    torch.manual_seed(0)
    torch.set_num_threads(cfg.get("threads") or os.cpu_count() or 1)

    def groups(c: int, max_groups: int = 8) -> int:
        return max(g for g in range(1, min(max_groups, c) + 1) if c % g == 0)

    class ConvBlock(nn.Module):
        def __init__(self, cin: int, cout: int):
            super().__init__()
            self.layers = nn.Sequential(
                nn.Conv2d(cin, cout, 3, padding=1, bias=False),
                nn.GroupNorm(groups(cout), cout, eps=1e-6),
                nn.ReLU(),
                nn.Conv2d(cout, cout, 3, padding=1, bias=False),
                nn.GroupNorm(groups(cout), cout, eps=1e-6),
                nn.ReLU(),
            )

        def forward(self, x):
            return self.layers(x)

    class AttentionGate(nn.Module):
        def __init__(self, cx: int, cg: int, cint: int):
            super().__init__()
            self.w_x = nn.Conv2d(cx, cint, 1, bias=False)
            self.w_g = nn.Conv2d(cg, cint, 1, bias=True)
            self.psi = nn.Conv2d(cint, 1, 1, bias=True)

        def forward(self, x, g):
            phi_g = F.interpolate(self.w_g(g), size=x.shape[2:], mode="bilinear", align_corners=False)
            alpha = torch.sigmoid(self.psi(F.relu(self.w_x(x) + phi_g)))
            return x * alpha

    class AttentionUNet(nn.Module):
        def __init__(self, cin: int, cout: int, features: list[int]):
            super().__init__()
            self.down = nn.ModuleList()
            c = cin
            for f in features:
                self.down.append(ConvBlock(c, f))
                c = f
            self.gates, self.ups, self.decs = nn.ModuleList(), nn.ModuleList(), nn.ModuleList()
            for level in range(len(features) - 2, -1, -1):
                f, fc = features[level], features[level + 1]
                self.gates.append(AttentionGate(f, fc, max(f // 2, 1)))
                self.ups.append(nn.ConvTranspose2d(fc, f, 2, stride=2))
                self.decs.append(ConvBlock(2 * f, f))
            self.head = nn.Conv2d(features[0], cout, 1)

        def forward(self, x):
            skips = []
            for i, block in enumerate(self.down):
                x = block(x)
                if i < len(self.down) - 1:
                    skips.append(x)
                    x = F.max_pool2d(x, 2)
            for gate, up, dec, skip in zip(self.gates, self.ups, self.decs, reversed(skips)):
                x = dec(torch.cat([gate(skip, x), up(x)], dim=1))
            return F.softplus(self.head(x))

    b, k, cin, cout = cfg["batch"], cfg["k"], cfg["cin"], cfg["cout"]
    model = AttentionUNet(cin, cout, list(cfg["features"]))
    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.random((b, cin, k, k), dtype=np.float32))
    y = torch.from_numpy(rng.random((b, cout, k, k), dtype=np.float32) * 0.1)
    if cfg["channels_last"]:
        model = model.to(memory_format=torch.channels_last)
        x = x.contiguous(memory_format=torch.channels_last)
        y = y.contiguous(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)

    def step() -> float:
        opt.zero_grad(set_to_none=True)
        loss = F.mse_loss(model(x), y)
        loss.backward()
        opt.step()
        return float(loss.detach())

    for _ in range(cfg["warmup"] + 1):
        step()
    res, loss = _time_steps(step, steps=cfg["steps"], batch=b)
    return {**res, "loss": loss, "torch": torch.__version__, "threads": torch.get_num_threads()}


# --------------------------------------------------------------------------- driver


def ensure_torch_venv() -> Path:
    """Path of .venv-torch's python, creating the venv with torch==2.13.0 if it is missing."""
    python = TORCH_VENV / "bin" / "python"
    if not python.exists():
        print(f"creating {TORCH_VENV.name} with {TORCH_REQUIREMENT} (once) ...", flush=True)
        subprocess.run(["python3", "-m", "venv", str(TORCH_VENV)], check=True)
        subprocess.run([str(TORCH_VENV / "bin" / "pip"), "install", TORCH_REQUIREMENT, "numpy"], check=True)
    return python


def run_worker(python: str, kind: str, cfg: dict, *, xla_flags: str = "") -> dict:
    """Run this script as a ``--<kind>-worker`` subprocess and parse its JSON result line."""
    env = dict(os.environ)
    if kind == "jax":
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + xla_flags).strip()
    cmd = [python, str(Path(__file__).resolve()), f"--{kind}-worker", json.dumps(cfg)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=ROOT)
    if proc.returncode != 0:
        return {"error": (proc.stderr.strip().splitlines() or ["exit %d" % proc.returncode])[-1]}
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    return {"error": "no result line"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes, seconds")
    parser.add_argument("--no-torch", action="store_true", help="skip the PyTorch rows")
    parser.add_argument("--flags", action="store_true", help="also sweep the XLA flag sets")
    parser.add_argument("--steps", type=int, default=None, help="timed steps per row")
    parser.add_argument("--rounds", type=int, default=2, help="interleaved repeats; best kept")
    args = parser.parse_args()

    if args.quick:
        cfg = dict(batch=8, k=16, cin=18, cout=3, features=[8, 16], warmup=1, steps=3)
    else:
        cfg = dict(batch=64, k=32, cin=18, cout=3, features=[16, 32, 64, 128], warmup=3, steps=15)
    if args.steps:
        cfg["steps"] = args.steps
    if args.quick:
        args.rounds = 1
    print(
        f"train step (fwd+bwd+Adam): batch {cfg['batch']}, K={cfg['k']}, "
        f"{cfg['cin']}->{cfg['cout']} channels, features {tuple(cfg['features'])}, "
        f"median of {cfg['steps']} steps, best of {args.rounds} rounds, {os.cpu_count()} CPU cores, "
        f"load average {os.getloadavg()[0]:.1f}",
        flush=True,
    )

    python = sys.executable
    jobs: list[tuple[str, str, dict, str]] = []  # (label, kind, cfg, xla_flags)
    for impl in ("auto", "im2col", "xla"):
        jobs.append((f"sssjax conv_impl={impl}", "jax", {**cfg, "conv_impl": impl}, ""))
    # What the sssjax CLI and experiment scripts run on a CPU machine (sssjax/hostdevices.py):
    # the batch split over one XLA host device per core.
    n_host = default_count()
    if n_host > 1 and cfg["batch"] % n_host == 0:
        jobs.insert(
            1,
            (
                f"sssjax auto [{n_host} host devices: CLI default]",
                "jax",
                {**cfg, "conv_impl": "auto", "devices": n_host},
                f"--xla_force_host_platform_device_count={n_host}",
            ),
        )
        jobs.insert(
            2,
            (
                f"sssjax auto, XLA only [{n_host} host devices]",
                "jax",
                {**cfg, "conv_impl": "auto", "devices": n_host, "native": False},
                f"--xla_force_host_platform_device_count={n_host}",
            ),
        )
    if args.flags:
        for name, (flags, devices, cores) in JAX_VARIANTS.items():
            job_cfg = {**cfg, "conv_impl": "auto", "devices": devices, "cores": cores}
            jobs.append((f"sssjax auto [{name}]", "jax", job_cfg, flags))
    if not args.no_torch:
        python = str(ensure_torch_venv())
        # --quick: one PyTorch row, so the whole run takes seconds of compute.
        for threads in (None,) if args.quick else (None, 1):
            for channels_last in (False,) if args.quick else (False, True):
                label = "pytorch " + ("channels_last" if channels_last else "NCHW")
                label += f" [{threads} thread]" if threads else ""
                job_cfg = {**cfg, "channels_last": channels_last, "threads": threads}
                jobs.append((label, "torch", job_cfg, ""))

    # The machine is shared: rows are interleaved over rounds and each keeps its best round.
    best: dict[str, dict] = {}
    for round_ in range(args.rounds):
        for label, kind, job_cfg, flags in jobs:
            exe = python if kind == "torch" else sys.executable
            res = run_worker(exe, kind, job_cfg, xla_flags=flags)
            print(f"  round {round_ + 1} {label}: {_fmt(res)}", flush=True)
            if "samples_per_s" in res and res["samples_per_s"] > best.get(label, {}).get("samples_per_s", 0):
                best[label] = res
            best.setdefault(label, res)
    rows = [(label, best[label]) for label, *_ in jobs]

    ok = {label: r for label, r in rows if "samples_per_s" in r}
    torch_best = max((r["samples_per_s"] for l, r in ok.items() if l.startswith("pytorch")), default=None)
    jax_best = max(((r["samples_per_s"], l) for l, r in ok.items() if l.startswith("sssjax")), default=None)
    print()
    print(f"{'row':<50} {'samples/s':>10} {'step ms':>9} {'CPU ms':>8} {'vs torch':>9}")
    for label, r in rows:
        if "samples_per_s" not in r:
            print(f"{label:<50} {'error: ' + r['error'][:60]}")
            continue
        ratio = f"{r['samples_per_s'] / torch_best:.2f}x" if torch_best else "-"
        print(f"{label:<50} {r['samples_per_s']:>10.1f} {r['step_ms']:>9.1f} {r['cpu_ms']:>8.0f} {ratio:>9}")
    if torch_best:
        print(f"ratio = samples/s / best PyTorch row ({torch_best:.1f} samples/s)")
        if jax_best:
            print(f"best sssjax row / best PyTorch row: {jax_best[0] / torch_best:.2f}x ({jax_best[1]})")


def _fmt(res: dict) -> str:
    if "samples_per_s" not in res:
        return "error: " + res["error"]
    return f"{res['samples_per_s']:.1f} samples/s ({res['step_ms']:.1f} ms/step, {res['cpu_ms']:.0f} CPU ms/step)"


if __name__ == "__main__":
    if "--jax-worker" in sys.argv:
        print(json.dumps(jax_worker(json.loads(sys.argv[sys.argv.index("--jax-worker") + 1]))))
    elif "--torch-worker" in sys.argv:
        print(json.dumps(torch_worker(json.loads(sys.argv[sys.argv.index("--torch-worker") + 1]))))
    else:
        main()
