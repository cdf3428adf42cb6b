"""Does XLA run a computation on a GPU stream of its own beside the program's other work?

Each case is one jitted program: `chain` (a 2000-step `lax.scan` of elementwise kernels, the
stand-in for MJX's many small kernels) beside a workload, either one after the other (`seq`) or
with the workload annotated for GPU stream 1 (`par`: `jax.experimental.compute_on`, XLA's
stream annotation). The workloads: a `lax.scan` of matmuls (`mm`: a loop), the same matmuls
unrolled by `lax.scan(unroll=True)` or in Python (no loop), a critic-sized regression of 128
SGD steps unrolled (`fit unrolled`), and with `--pallas` unrolled matmuls each followed by a
Pallas kernel. `in scan` puts the pair in a 2-step scan (a training chunk), `vmapped` vmaps
that (the seeds). Overlap shows as `par` taking about max(chain, workload) instead of their
sum. A case that fails to compile prints XLA's error. Off a GPU the annotation is left out (CPU
runs are a check of the script).

    python benchmarks/stream_probe.py                             # GPU: every case but Pallas'
    python benchmarks/stream_probe.py --small --out /tmp/s.json   # CPU, tiny shapes
"""

from __future__ import annotations

import argparse
import inspect
import os
import sys
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import records  # noqa: E402

from mbca_jax.run import xla_flags  # noqa: E402
from mbca_jax.run.hardware import card_name  # noqa: E402


def beside(fn: Callable, stream: int = 1) -> Callable:
    """`fn` annotated to run on GPU stream `stream` (`compute_on`, either JAX API); off a GPU,
    `fn` itself."""
    if jax.default_backend() != "gpu":
        return fn
    from jax.experimental import compute_on as co

    first = next(iter(inspect.signature(co.compute_on).parameters))
    if first == "compute_type":  # the context manager (jax <= 0.10)
        jitted = jax.jit(fn)

        def run(*args):
            with co.compute_on(f"gpu_stream:{stream}"):
                return jitted(*args)

        return run
    wrap = getattr(co, "compute_on2", co.compute_on)
    kwargs = {"compute_type": f"gpu_stream:{stream}"}
    if "out_memory_spaces" in inspect.signature(wrap).parameters:
        kwargs["out_memory_spaces"] = jax.memory.Space.Device
    return wrap(fn, **kwargs)


def _double_plus_one(x_ref, o_ref):
    o_ref[...] = x_ref[...] * 0.5 + 0.001


def make_cases(
    chain_len: int, mm_len: int, width: int, fit_len: int, pallas: bool
) -> tuple[dict[str, Callable], tuple]:
    interpret = jax.default_backend() != "gpu"

    def chain(y):
        body = lambda y, _: (jnp.sin(y) * 1.0001 + 0.001, None)  # noqa: E731
        return jax.lax.scan(body, y, None, length=chain_len)[0]

    def mm(w):
        return jax.lax.scan(lambda w, _: (jnp.tanh(w @ w) * 0.5, None), w, None, length=mm_len)[0]

    def mm_scan_unrolled(w):  # lax.scan(unroll=True): does XLA still see a loop?
        body = lambda w, _: (jnp.tanh(w @ w) * 0.5, None)  # noqa: E731
        return jax.lax.scan(body, w, None, length=mm_len, unroll=True)[0]

    def mm_unrolled(w):
        for _ in range(mm_len):
            w = jnp.tanh(w @ w) * 0.5
        return w

    def fit_unrolled(w):  # a critic-sized regression: `fit_len` SGD steps of a 64-64-1 MLP
        x = jnp.tile(w[:64, :64], (32, 1))  # (2048, 64)
        target = jnp.sin(x[:, 0])
        params = (w[:64, :64], w[:64, 0])

        def loss(p):
            h = jnp.tanh(x @ p[0])
            return jnp.mean((h @ p[1] - target) ** 2)

        for _ in range(fit_len):
            params = jax.tree.map(lambda a, g: a - 0.01 * g, params, jax.grad(loss)(params))
        return w.at[:64, :64].set(params[0]).at[:64, 0].set(params[1])

    kernel = pl.pallas_call(
        _double_plus_one,
        out_shape=jax.ShapeDtypeStruct((width, width), jnp.float32),
        interpret=interpret,
    )

    def pallas_unrolled(w):  # each call site is a Triton kernel of its own (compiled apart)
        for _ in range(mm_len):
            w = kernel(jnp.tanh(w @ w))
        return w

    def outer(f):
        return lambda y, w: jax.lax.scan(lambda c, _: (f(*c), None), (y, w), None, length=2)[0]

    works = [
        ("mm", mm),
        ("mm scan unroll=True", mm_scan_unrolled),
        ("mm unrolled", mm_unrolled),
        ("fit unrolled", fit_unrolled),
    ]
    if pallas:
        works.append(("pallas unrolled", pallas_unrolled))
    cases: dict[str, Callable] = {"chain": lambda y, w: (chain(y), w)}
    for name, work in works:
        cases[name] = lambda y, w, work=work: (y, work(w))
        cases[f"{name}: seq"] = lambda y, w, work=work: (chain(y), work(w))
        cases[f"{name}: par"] = lambda y, w, work=work: (chain(y), beside(work)(w))
        if name != "mm":  # the loop's in-scan forms failed as its plain par did (jax 0.11.2)
            cases[f"{name}: seq in scan"] = outer(lambda y, w, work=work: (chain(y), work(w)))
            cases[f"{name}: par in scan"] = outer(
                lambda y, w, work=work: (chain(y), beside(work)(w))
            )
            cases[f"{name}: par in scan, vmapped"] = lambda y, w, work=work: jax.vmap(
                outer(lambda y, w: (chain(y), beside(work)(w)))
            )(y[None], w[None])
    args = (jnp.ones((4096,)), jnp.ones((width, width)) * 0.01)
    return cases, args


def time_case(fn: Callable, args: tuple, repeats: int) -> dict:
    try:
        t = time.perf_counter()
        f = jax.jit(fn).lower(*args).compile()  # compiled once: timed and its HLO read
        compile_s = time.perf_counter() - t
        jax.block_until_ready(f(*args))  # warm-up
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            jax.block_until_ready(f(*args))
            times.append(time.perf_counter() - t)
        hlo = f.as_text() or ""
        return {
            "ms": 1e3 * sum(times) / len(times),
            "compile_s": compile_s,
            "annotated": "_xla_stream_annotation" in hlo or "call-start" in hlo,
        }
    except Exception as e:  # a probe: the error is the result
        return {"error": f"{type(e).__name__}: {str(e).splitlines()[0][:300]}"}


def main(argv: list[str] | None = None) -> dict:
    xla_flags.for_this_process()  # before the first JAX computation
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--small", action="store_true", help="tiny shapes (a CPU check)")
    p.add_argument("--chain-len", type=int, default=2000, help="steps of the elementwise scan")
    p.add_argument("--mm-len", type=int, default=500, help="matmuls of the matmul workloads")
    p.add_argument("--width", type=int, default=1024, help="the matmuls' width")
    p.add_argument("--fit-len", type=int, default=128, help="SGD steps of the fit workload")
    p.add_argument(
        "--pallas", action="store_true", help="add the Pallas workload (~1.3 s of compile a kernel)"
    )
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--cases", default="", help="case names separated by ';' (default: all)")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    shape = (
        (20, 4, 64, 4) if args.small else (args.chain_len, args.mm_len, args.width, args.fit_len)
    )
    cases, inputs = make_cases(*shape, pallas=args.pallas)
    if args.cases:
        wanted = [c.strip() for c in args.cases.split(";")]
        unknown = sorted(set(wanted) - set(cases))
        if unknown:
            p.error(f"unknown --cases {unknown}; choose from {sorted(cases)}")
        cases = {k: cases[k] for k in wanted}
    rows: dict[str, dict] = {}
    record = {
        **records.stamp(card_name()),
        "shape": dict(zip(("chain_len", "mm_len", "width", "fit_len"), shape, strict=True)),
        "repeats": args.repeats,
        "cases": rows,
    }
    kept = records.load(args.out) if args.out else []
    print(
        f"jax {jax.__version__}, {card_name()}; chain {shape[0]} steps, "
        f"{shape[1]} matmuls of {shape[2]}x{shape[2]}, {shape[3]} fit steps"
    )
    print(f"{'case':40s} {'ms':>9s} {'compile s':>10s}  annotated / error")
    for name, fn in cases.items():
        r = time_case(fn, inputs, args.repeats)
        rows[name] = r
        if "error" in r:
            print(f"{name:40s} {'-':>9s} {'-':>10s}  {r['error']}")
        else:
            print(f"{name:40s} {r['ms']:9.2f} {r['compile_s']:10.1f}  {r['annotated']}")
        if args.out:  # after each case: a run cut short keeps what it measured
            records.save(args.out, [*kept, record])
    for name, r in rows.items():  # annotated against the same work in the program's order
        seq = rows.get(name.replace(": par", ": seq"), {})
        if ": par" in name and "ms" in r and "ms" in seq:
            print(f"{name}: {r['ms'] / seq['ms']:.2f} x its seq (overlap reads below 1)")
    return record


if __name__ == "__main__":
    main()
