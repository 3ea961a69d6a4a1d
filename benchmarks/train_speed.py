"""Frames per second of the real recipe, eager and compiled, measured side by side.

    python benchmarks/train_speed.py                     # Walker2d, UTD 1, CPU
    python benchmarks/train_speed.py --env Hopper --frames 4000

Each mode runs ``recipes/vdrl.py`` in a subprocess with the paper's networks and settings, learning from
the first batch after ``--warmup`` random frames; fps is the median of ``time/fps`` over the batches after
the first learning batch (the first one carries the compilation). Evaluation is switched off: fps is
training throughput.
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

ROOT = Path(__file__).resolve().parents[1]


def fps_of_run(env: str, frames: int, warmup: int, batch: int, compile_: bool, device: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        args = [
            sys.executable, str(ROOT / "recipes" / "vdrl.py"), f"env={env}", f"collector.total_frames={frames}",
            f"collector.init_random_frames={warmup}", f"collector.frames_per_batch={batch}",
            f"eval.interval={10 * frames}", f"checkpoint.interval={10 * frames}", f"compile={str(compile_).lower()}",
            f"device={device}", f"hydra.run.dir={tmp}/run",
        ]
        subprocess.run(args, check=True, cwd=tmp, stdout=subprocess.DEVNULL)
        events = next((Path(tmp) / "run" / "tb").glob("events.*"))
        acc = EventAccumulator(str(events))
        acc.Reload()
        fps = [(e.step, e.value) for e in acc.Scalars("time/fps") if e.step > warmup + batch]
        update_ms = [e.value for e in acc.Scalars("time/update_ms") if e.step > warmup + batch]
    return {"fps": statistics.median(v for _, v in fps), "update_ms": statistics.median(update_ms), "batches": len(fps)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Walker2d")
    parser.add_argument("--frames", type=int, default=3000)
    parser.add_argument("--warmup", type=int, default=1000)
    parser.add_argument("--batch", type=int, default=500, help="frames per collection batch (= updates at UTD 1)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--no-compile", action="store_true")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    results = {}
    for mode in ["eager"] + ([] if args.no_compile else ["compile"]):
        results[mode] = fps_of_run(args.env, args.frames, args.warmup, args.batch, mode == "compile", args.device)
        r = results[mode]
        hours = 800_000 / r["fps"] / 3600
        print(f"{args.env} {mode:8s} {r['fps']:6.1f} fps  {r['update_ms']:6.1f} ms/update  "
              f"800k steps in {hours:5.1f} h  (median of {r['batches']} batches)", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"env": args.env, "device": args.device, **results}, indent=2))


if __name__ == "__main__":
    main()
