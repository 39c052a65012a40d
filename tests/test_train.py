"""Training (sssjax.train): learning, resume, data parallelism, bad input."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from conftest import CHILD_TIMEOUT, smoke_train_config
from sssjax.io.dataset import TEST, TRAIN, FootprintDataset, SplitConfig, write_dataset
from sssjax.train import NonFiniteLoss
from sssjax.jobs.train import mean_footprint_baseline, train_and_evaluate
from sssjax.io.run import read_metrics


@pytest.mark.slow
@pytest.mark.parametrize("parameterisation, bound", [("raw", 0.8), ("energy_shape", 0.9)])
def test_training_beats_mean_footprint(tmp_path, smoke_dataset, parameterisation, bound):
    """A short smoke training run (150 steps, the paper's random 85:15 split) brings the
    test-split footprint MSE below that of predicting the training mean footprint everywhere:
    under 0.8x for the paper's raw footprints, under 0.9x with the measured energy
    (energy_shape). Measured here: 0.64x and 0.68x. With the dot-consistent targets, whose
    energies are fitted to reproduce the white/HF captures (light leaving a pixel), the measured
    light arriving at the pixel is a worse energy than the network's own (energy_shape behind
    raw)."""
    config = smoke_train_config(smoke_dataset, train__steps=150, train__eval_every=150)
    config.data.split.kind = "random"
    config.model.parameterisation = parameterisation
    res = train_and_evaluate(config, tmp_path / "run", progress=False)
    ds = FootprintDataset(smoke_dataset)
    labels = ds.split(SplitConfig(**config.data.split.to_dict()))
    base = mean_footprint_baseline(ds, np.flatnonzero(labels == TRAIN), np.flatnonzero(labels == TEST))
    print(parameterisation, "test mse", res["test"]["mse"], "mean-footprint mse", base["mse"])
    assert res["test"]["mse"] < bound * base["mse"]
    assert (tmp_path / "run" / "config.json").exists()
    logged = read_metrics(tmp_path / "run")
    assert {"loss", "loss/footprint", "grad_norm", "update_norm"} <= set(logged[0])
    assert list((tmp_path / "run" / "tb").iterdir())


@pytest.mark.slow
def test_resume_continues_the_same_curve(tmp_path, smoke_dataset):
    """Training 40 steps in two halves (the second resuming from the first's checkpoint) gives
    the same logged losses as 40 uninterrupted steps."""
    full = smoke_train_config(smoke_dataset, train__steps=40, train__ckpt_every=20, train__eval_every=1000)
    train_and_evaluate(full, tmp_path / "a", progress=False)
    half = smoke_train_config(smoke_dataset, train__steps=20, train__ckpt_every=20, train__eval_every=1000)
    train_and_evaluate(half, tmp_path / "b", progress=False)
    train_and_evaluate(full, tmp_path / "b", progress=False)
    la = [m["loss"] for m in read_metrics(tmp_path / "a") if m["split"] == "train"]
    lb = [m["loss"] for m in read_metrics(tmp_path / "b") if m["split"] == "train"]
    steps_b = [m["step"] for m in read_metrics(tmp_path / "b") if m["split"] == "train"]
    assert steps_b == [10, 20, 20, 30, 40] or steps_b == [10, 20, 30, 40]
    lb_unique = {s: l for s, l in zip(steps_b, lb)}
    np.testing.assert_allclose([lb_unique[s] for s in (10, 20, 30, 40)], la, rtol=1e-5)


@pytest.mark.slow
def test_four_fake_devices_match_one(tmp_path, smoke_dataset):
    """Data-parallel training over 4 fake CPU devices gives the same loss curve as 1 device
    (within float tolerance): the batch is sharded, the state replicated."""
    script = textwrap.dedent(f"""
        import json, sys
        sys.path.insert(0, "tests")
        import jax
        from conftest import smoke_train_config
        from sssjax.jobs.train import train_and_evaluate
        from sssjax.io.run import read_metrics
        c = smoke_train_config({str(smoke_dataset)!r}, train__steps=20, train__eval_every=1000, train__log_every=1)
        train_and_evaluate(c, sys.argv[1], progress=False)
        print(json.dumps({{"devices": jax.local_device_count(),
                          "loss": [m["loss"] for m in read_metrics(sys.argv[1]) if m["split"] == "train"]}}))
    """)
    # Both processes at once: each is mostly single-threaded XLA compiles.
    procs = {
        n: subprocess.Popen(
            [sys.executable, "-c", script, str(tmp_path / f"d{n}")],
            env=dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n}"),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for n in (1, 4)
    }
    out = {}
    try:
        for n, proc in procs.items():
            stdout, stderr = proc.communicate(timeout=CHILD_TIMEOUT)
            assert proc.returncode == 0, stderr[-2000:]
            out[n] = json.loads(stdout.strip().splitlines()[-1])
    finally:  # a timeout or a failed assertion leaves no process behind (as subprocess.run's kill did)
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    assert out[4]["devices"] == 4 and out[1]["devices"] == 1
    # The first step's loss is the same forward pass on the same parameters: equal to float32
    # rounding. Sharded gradients are then summed in another order (per-device partial sums,
    # then an all-reduce), and Adam's normalisation amplifies that rounding over the steps
    # (measured with the native CPU kernels: 0.04% apart at step 10, 0.2-1.7% over steps 12-20;
    # from the init compiled without LLVM's optimizations, whose values differ by a few ulps:
    # at most 0.2% over steps 1-15, then 1-7.4% over steps 16-20, where the loss falls steeply;
    # the sharded gradients themselves match to 1e-5, test_kernels.py).
    assert len(out[1]["loss"]) == 20
    np.testing.assert_allclose(out[4]["loss"][0], out[1]["loss"][0], rtol=1e-5)
    np.testing.assert_allclose(out[4]["loss"][:10], out[1]["loss"][:10], rtol=5e-3)
    np.testing.assert_allclose(out[4]["loss"][:15], out[1]["loss"][:15], rtol=1e-2)
    np.testing.assert_allclose(out[4]["loss"], out[1]["loss"], rtol=0.15)


def test_non_finite_loss_stops_loudly(tmp_path):
    """A dataset whose targets overflow the loss (a finite float32 whose square is infinite) makes
    training stop with NonFiniteLoss naming the step. (A NaN in a dataset is refused when it is
    opened: tests/test_bad_input.py.)"""
    rng = np.random.default_rng(0)
    n, k = 64, 16
    part = {
        "inputs": rng.random((n, k, k, 18), np.float32),
        "targets": rng.random((n, k, k, 3), np.float32),
        "coords": np.stack([np.arange(n) // 8 * 16, np.arange(n) % 8 * 16], 1),
        "jacobian": np.ones(n, np.float32),
        "light": np.ones((n, 3), np.float32),
    }
    part["targets"][3, 2, 2, 1] = 3e38
    ds = write_dataset(
        tmp_path / "ds",
        [part],
        [{"name": "x/front", "object": "x", "view": "front"}],
        k=k,
        target_scale=1.0,
        dtype="float32",
    )
    config = smoke_train_config(ds, train__steps=20, train__log_every=5)
    config.data.split.test_fraction = 0.0
    with pytest.raises(NonFiniteLoss, match=r"non-finite training metrics at step (5|10): .*'loss': inf"):
        train_and_evaluate(config, tmp_path / "run", progress=False)


def test_bad_training_config(tmp_path, smoke_dataset):
    """A loss weight naming an unknown term, a batch not divisible by the devices, a missing
    dataset, and a cosine warm-up as long as the run are clear errors (the last before the run
    folder gets a config, a basis or a checkpoint)."""
    c = smoke_train_config(smoke_dataset)
    c.loss.weights.bogus = 1.0
    with pytest.raises(ValueError, match="names term 'bogus'"):
        train_and_evaluate(c, tmp_path / "a", progress=False)
    c = smoke_train_config(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="dataset.json: missing"):
        train_and_evaluate(c, tmp_path / "b", progress=False)
    c = smoke_train_config(smoke_dataset, train__steps=20)
    c.optim.schedule, c.optim.warmup_steps = "cosine", 20
    with pytest.raises(ValueError, match=r"the run's 20 steps must exceed optim\.warmup_steps=20"):
        train_and_evaluate(c, tmp_path / "c", progress=False)
    assert not {"config.json", "basis.npy", "checkpoints"} & {p.name for p in (tmp_path / "c").glob("*")}


def test_data_parallel_count_divides_the_batch() -> None:
    """Training uses the most local devices that split the batch evenly (all of them when the
    device count divides it), and rejects empty batches or device lists by name."""
    from sssjax.train import data_parallel_count

    assert [data_parallel_count(n, 64) for n in (1, 2, 3, 4, 6, 8, 128)] == [1, 2, 2, 4, 4, 8, 64]
    assert data_parallel_count(4, 6) == 3
    with pytest.raises(ValueError, match="batch"):
        data_parallel_count(2, 0)


def test_configure_host_devices_respects_the_user() -> None:
    """The CLI's XLA CPU device count: the core count by default (capped), SSSJAX_CPU_DEVICES when
    set, a benchmark's fixed count over both, never overriding a count already in XLA_FLAGS (other
    flags kept), and a clear error naming SSSJAX_CPU_DEVICES or count for a value that is not a
    positive integer."""
    from sssjax.hostdevices import FLAG, MAX_DEFAULT_DEVICES, configure_host_devices, default_count

    env = {"XLA_FLAGS": "--xla_cpu_enable_fast_math=false"}
    assert configure_host_devices(env) == default_count() <= MAX_DEFAULT_DEVICES
    assert env["XLA_FLAGS"] == f"--xla_cpu_enable_fast_math=false {FLAG}={default_count()}"
    env = {"SSSJAX_CPU_DEVICES": "3"}
    assert configure_host_devices(env) == 3 and env["XLA_FLAGS"] == f"{FLAG}=3"
    env = {"XLA_FLAGS": f"{FLAG}=5", "SSSJAX_CPU_DEVICES": "3"}
    assert configure_host_devices(env) is None and env["XLA_FLAGS"] == f"{FLAG}=5"
    for bad in ("0", "two", "-1"):
        with pytest.raises(ValueError, match="SSSJAX_CPU_DEVICES"):
            configure_host_devices({"SSSJAX_CPU_DEVICES": bad})
    env = {"SSSJAX_CPU_DEVICES": "3"}
    assert configure_host_devices(env, count=2) == 2 and env["XLA_FLAGS"] == f"{FLAG}=2"
    with pytest.raises(ValueError, match="count=0"):
        configure_host_devices({}, count=0)


def test_configure_compile_cache_respects_the_user(tmp_path) -> None:
    """The CLI's persistent XLA compilation cache: sssjax's per-user folder under XDG_CACHE_HOME
    by default, SSSJAX_XLA_CACHE when set, off for SSSJAX_XLA_CACHE=0, and never over a
    JAX_COMPILATION_CACHE_DIR the user set; and a fresh process's second compile of the same
    program is read from that folder (JAX's cache counts the hit)."""
    import subprocess
    import sys

    from conftest import CHILD_TIMEOUT
    from sssjax.hostdevices import configure_compile_cache

    env = {"XDG_CACHE_HOME": str(tmp_path)}
    assert configure_compile_cache(env) == str(tmp_path / "sssjax" / "xla") == env["JAX_COMPILATION_CACHE_DIR"]
    env = {"SSSJAX_XLA_CACHE": str(tmp_path / "mine")}
    assert configure_compile_cache(env) == str(tmp_path / "mine")
    env = {"SSSJAX_XLA_CACHE": "0"}
    assert configure_compile_cache(env) is None and "JAX_COMPILATION_CACHE_DIR" not in env
    env = {"JAX_COMPILATION_CACHE_DIR": "/elsewhere", "SSSJAX_XLA_CACHE": str(tmp_path)}
    assert configure_compile_cache(env) is None and env["JAX_COMPILATION_CACHE_DIR"] == "/elsewhere"

    script = (
        "import os, sys\n"
        "from sssjax.hostdevices import configure_compile_cache\n"
        "os.environ.pop('JAX_COMPILATION_CACHE_DIR', None)\n"
        "os.environ['JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS'] = '0'\n"
        "configure_compile_cache()\n"
        "import jax, jax.numpy as jnp\n"
        "from jax._src import monitoring\n"
        "hits = []\n"
        "monitoring.register_event_listener(lambda e, **kw: hits.append(e) if 'cache_hits' in e else None)\n"
        "jax.jit(lambda x: jnp.sin(x) * 3 + x ** 2)(jnp.arange(7.0)).block_until_ready()\n"
        "print('HITS', len(hits))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["SSSJAX_XLA_CACHE"] = str(tmp_path / "shared")
    runs = [subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env,
                           timeout=CHILD_TIMEOUT) for _ in range(2)]  # fmt: skip
    assert all(r.returncode == 0 for r in runs), runs[-1].stderr[-2000:]
    assert "HITS 0" in runs[0].stdout and "HITS 0" not in runs[1].stdout, (runs[0].stdout, runs[1].stdout)
    assert any((tmp_path / "shared").iterdir())


def test_cosine_schedule_warms_up_then_decays_to_its_end_fraction() -> None:
    """The cosine learning rate rises linearly from 0 to ``lr`` over the warm-up, then follows
    ``lr_end + (lr - lr_end) (1 + cos(pi (t - w) / (T - w))) / 2`` (Loshchilov & Hutter 2017) down to
    ``lr * end_fraction`` at the run's last step; the constant schedule is ``lr`` itself; a run no
    longer than its warm-up is an error naming the key."""
    from sssjax.train import learning_rate

    cfg = dict(lr=1e-3, schedule="cosine", warmup_steps=10, end_fraction=0.05)
    lr = learning_rate(cfg, steps=110)
    t = np.arange(0, 111)
    expected = np.where(
        t < 10, 1e-3 * t / 10, 5e-5 + (1e-3 - 5e-5) * 0.5 * (1 + np.cos(np.pi * np.clip(t - 10, 0, 100) / 100))
    )
    np.testing.assert_allclose([float(lr(s)) for s in t], expected, rtol=1e-5, atol=1e-9)
    assert learning_rate(dict(lr=1e-3), steps=None) == 1e-3
    with pytest.raises(ValueError, match=r"optim\.warmup_steps=10"):
        learning_rate(cfg, steps=10)


@pytest.mark.slow
def test_a_cosine_run_trains_and_restores(tmp_path, smoke_dataset):
    """A run trained with the cosine schedule restores from its checkpoint (the optimiser state's
    structure does not depend on the run's length) and its predictor is the trained one."""
    from sssjax.io.run import load_run

    c = smoke_train_config(smoke_dataset, train__steps=6, train__ckpt_every=6, train__eval_every=1000)
    c.optim.schedule, c.optim.warmup_steps = "cosine", 2
    train_and_evaluate(c, tmp_path / "run", progress=False)
    config, _, params, _, step = load_run(tmp_path / "run")
    assert step == 6 and config.optim.schedule == "cosine" and params is not None


@pytest.mark.slow
def test_the_cpu_init_compiled_without_llvm_optimizations_draws_the_default_init():
    """create_state compiles the model's init without LLVM's optimizations on the CPU (a compile
    of seconds, not tens): its parameters equal jax.jit(model.init)'s to a few float32 roundings
    (the LLVM levels contract multiply-adds differently; measured at most 3 ulps)."""
    import jax
    import jax.numpy as jnp
    import optax

    import flax.linen as nn

    from sssjax.train import create_state

    class Small(nn.Module):  # the layers the U-Net initialises (lecun-normal kernels, zero biases)
        @nn.compact
        def __call__(self, x):
            x = nn.relu(nn.Conv(8, (3, 3))(x))
            return nn.Dense(3)(nn.GroupNorm(num_groups=4)(nn.Conv(8, (3, 3))(x)))

    model = Small()
    state = create_state(jax.random.key(0), model, optax.adam(1e-3), k=16, in_channels=6)
    ref = jax.jit(model.init)(jax.random.key(0), jnp.zeros((1, 16, 16, 6)))["params"]
    assert jax.tree.structure(state.params) == jax.tree.structure(ref)
    for got, want in zip(jax.tree.leaves(state.params), jax.tree.leaves(ref)):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=5e-7, atol=1e-7 * float(np.abs(want).max()))
