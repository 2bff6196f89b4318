"""ONNX Runtime latency of an exported model: p50/p99 per batch size and thread count.

    python -m hilo_models.bench_ort [--onnx PATH.onnx | --variant command|passive]
        [--batches 100,300,1000] [--threads 1,2] [--iters 200] [--spinning]

Sessions are configured as the daemon's (see onnx_io.ort_session: sequential,
full graph optimisation, no memory pattern, spinning off unless --spinning).
Without --onnx, the seeded untrained model of --variant is exported to a
temporary file. Timings are of `session.run` alone on synthetic inputs; the
1-minute load average is printed because other processes skew them.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from .export import export_model
from .onnx_io import ort_session, run_session
from .synthetic import synthetic_inputs
from .wayformer import build_model, count_parameters


def time_session(sess, inputs: dict[str, np.ndarray], iters: int, warmup: int) -> np.ndarray:
    """Seconds of each of `iters` timed runs after `warmup` untimed ones."""
    for _ in range(warmup):
        run_session(sess, inputs)
    out = np.empty(iters)
    for i in range(iters):
        start = time.perf_counter()
        run_session(sess, inputs)
        out[i] = time.perf_counter() - start
    return out


def bench(path: Path, batches: list[int], threads: list[int], iters: int, warmup: int,
          spinning: bool, variant: str) -> None:
    """Print one line per (threads, batch)."""
    print(f"model {path} ({path.stat().st_size / 1024:.0f} KiB), spinning={'on' if spinning else 'off'}, "
          f"load average {os.getloadavg()[0]:.2f}")
    print(f"{'threads':>7} {'B':>6} {'p50 ms':>8} {'p99 ms':>8} {'min ms':>8} {'us/agent':>9}")
    for n_threads in threads:
        sess = ort_session(path, threads=n_threads, spinning=spinning)
        for b in batches:
            inputs = synthetic_inputs(b, variant, seed=b)
            t = time_session(sess, inputs, iters, warmup) * 1e3  # ms
            p50, p99 = np.percentile(t, 50), np.percentile(t, 99)
            print(f"{n_threads:>7} {b:>6} {p50:>8.2f} {p99:>8.2f} {t.min():>8.2f} {1e3 * p50 / b:>9.1f}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hilo_models.bench_ort", description=__doc__.split("\n")[0])
    p.add_argument("--onnx", type=Path, help="model to time (default: export the seeded untrained one)")
    p.add_argument("--variant", default="command", choices=["command", "passive"])
    p.add_argument("--batches", default="100,300,1000")
    p.add_argument("--threads", default="1,2")
    p.add_argument("--iters", type=int, default=200)
    p.add_argument("--warmup", type=int, default=20)
    p.add_argument("--spinning", action="store_true", help="let intra-op threads spin")
    args = p.parse_args(argv)
    batches = [int(b) for b in args.batches.split(",")]
    threads = [int(t) for t in args.threads.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        path = args.onnx
        variant = args.variant
        if path is None:
            model = build_model(variant)
            path = export_model(model, Path(tmp) / f"{variant}.onnx", seed=0)
            print(f"untrained {variant} model, {count_parameters(model)} parameters, {model.cfg}")
        else:
            import onnx

            meta = {m.key: m.value for m in onnx.load(str(path)).metadata_props}
            variant = meta.get("hilo.variant", variant)
        bench(path, batches, threads, args.iters, args.warmup, args.spinning, variant)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
